"""Preview pictures of clouds and planes (software rendering, no GUI)."""

from lvlgpu.render.preview import PALETTE, plane_color, render_preview

__all__ = ["PALETTE", "plane_color", "render_preview"]
