"""The scanner simulator: a furnished, textured room seen by the rotary rangefinder, with truth.

- :func:`default_room` / :class:`Room`: the scene (axis-aligned textured rectangles).
- :func:`render_frame`: one camera frame at a head angle (the simulated camera of the hardware).
- :func:`simulate_scanset`: a whole scan set on disk, truth beside it in ``<scan set>.truth/``.
- :func:`load_truth`: read that truth back.
- :func:`sample_room_cloud`: the room as a rotated, noisy point cloud with plane truth.
"""

from lvlgpu.sim.cloud import sample_room_cloud
from lvlgpu.sim.render import frame_axes, laser_rows, render_frame
from lvlgpu.sim.room import Region, Room, Surface, Texture, default_room
from lvlgpu.sim.scan import SimResult, load_truth, sim_config, simulate_scanset, truth_dir_for

__all__ = ["Room", "Surface", "Texture", "Region", "default_room", "render_frame", "laser_rows",
           "frame_axes", "simulate_scanset", "SimResult", "load_truth", "sim_config", "truth_dir_for",
           "sample_room_cloud"]
