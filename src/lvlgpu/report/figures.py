"""The rangefinder's figures of a scan, and small SVG plots of them (no plotting library).

:func:`rangefinder_figures` takes what :func:`lvlgpu.rangefinder.scan_to_cloud` returned; the
plots are inline SVG, drawn here, so the page needs no script for them.
"""

from __future__ import annotations

import math

import numpy as np

from lvlgpu.report.html import esc

PLOT_SIZE = (560, 220)
_MARGIN = (52, 12, 14, 34)  # left, right, top, bottom
RELIABLE_COLOR = "#1f77b4"
FALLBACK_COLOR = "#d62728"


def rangefinder_figures(cloud, *, steps: int | None = None) -> dict | None:
    """Per-frame and per-pair figures of a scan's cloud, or None for a cloud read from a file.

    Args:
        cloud: a :class:`lvlgpu.engine.cloud.CloudResult` (its ``extra["frame"]``,
            ``shifts`` and ``stats``); anything without ``shifts`` gives None.
        steps: the scan's K, to name the last frame's partner (frame 0) in a whole turn.

    Returns:
        ``{"frames": [k...], "points_per_frame": [...], "rows_per_frame": R,
        "coverage": [points / R per frame], "pairs": [[k, k+1 mod K]...], "dx": [...],
        "measured_dx": [... or None], "score": [...], "reliable": [...], "standard_shift_px"}``.
    """
    shifts = getattr(cloud, "shifts", None)
    stats = getattr(cloud, "stats", None) or {}
    if shifts is None:
        return None
    counts = stats.get("counts", {})
    n_frames = int(counts.get("frames", len(shifts)))
    frame = np.asarray(getattr(cloud, "extra", {}).get("frame", np.zeros(0, np.int32)), np.int64)
    first = int(frame.min()) if frame.size else 0
    per_frame = np.bincount(frame - first, minlength=n_frames)[:n_frames] if frame.size \
        else np.zeros(n_frames, np.int64)
    rows = counts.get("rows_analysed", 0) / n_frames if n_frames else 0
    coverage = per_frame / rows if rows else np.zeros(n_frames)
    frames = np.arange(first, first + n_frames)
    nxt = (frames + 1) % steps if steps else frames + 1
    measured = np.asarray(shifts.measured_dx, np.float64)
    return {"frames": frames.tolist(), "points_per_frame": per_frame.tolist(),
            "rows_per_frame": rows, "coverage": np.round(coverage, 4).tolist(),
            "pairs": [[int(a), int(b)] for a, b in zip(frames, nxt)],
            "dx": np.round(np.asarray(shifts.dx, np.float64), 3).tolist(),
            "measured_dx": [None if not math.isfinite(v) else round(v, 3) for v in measured],
            "score": np.round(np.asarray(shifts.score, np.float64), 4).tolist(),
            "reliable": [bool(r) for r in shifts.reliable],
            "standard_shift_px": stats.get("standard_shift_px")}


# ----------------------------------------------------------------------------------------------
# SVG


class _Axes:
    """Data -> pixel mapping of one plot, with nice ticks."""

    def __init__(self, x_range, y_range, size=PLOT_SIZE):
        self.w, self.h = size
        left, right, top, bottom = _MARGIN
        self.box = (left, top, self.w - right, self.h - bottom)
        self.x0, self.x1 = _padded(*x_range)
        self.y0, self.y1 = _padded(*y_range)

    def x(self, v) -> float:
        l, _, r, _ = self.box
        return l + (v - self.x0) / (self.x1 - self.x0) * (r - l)

    def y(self, v) -> float:
        _, t, _, b = self.box
        return b - (v - self.y0) / (self.y1 - self.y0) * (b - t)

    def frame(self, x_label: str, y_label: str, y_fmt=lambda v: f"{v:g}") -> str:
        l, t, r, b = self.box
        out = [f'<rect x="{l}" y="{t}" width="{r - l}" height="{b - t}" fill="#fff" stroke="#c9ced3"/>']
        for v in _ticks(self.y0, self.y1):
            y = self.y(v)
            out.append(f'<line x1="{l}" x2="{r}" y1="{y:.1f}" y2="{y:.1f}" stroke="#eceff1"/>'
                       f'<text x="{l - 5}" y="{y + 4:.1f}" text-anchor="end">{esc(y_fmt(v))}</text>')
        for v in _ticks(self.x0, self.x1):
            x = self.x(v)
            out.append(f'<text x="{x:.1f}" y="{b + 14}" text-anchor="middle">{v:g}</text>')
        out.append(f'<text x="{(l + r) / 2:.1f}" y="{self.h - 3}" text-anchor="middle">{esc(x_label)}</text>'
                   f'<text transform="translate(12 {(t + b) / 2:.1f}) rotate(-90)" '
                   f'text-anchor="middle">{esc(y_label)}</text>')
        return "".join(out)

    def svg(self, content: str, label: str) -> str:
        return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{self.w}" height="{self.h}" '
                f'viewBox="0 0 {self.w} {self.h}" role="img" aria-label="{esc(label)}">{content}</svg>')


def _padded(lo: float, hi: float) -> tuple[float, float]:
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return 0.0, 1.0
    if hi - lo < 1e-9:
        return lo - 0.5, hi + 0.5
    return lo, hi


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values between lo and hi (1, 2 or 5 times a power of ten apart)."""
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    return [round(first + i * step, 10) for i in range(int((hi - first) / step + 1e-9) + 1)]


def _polyline(ax: _Axes, xs, ys, color: str) -> str:
    pts = " ".join(f"{ax.x(x):.1f},{ax.y(y):.1f}" for x, y in zip(xs, ys))
    return f'<polyline points="{pts}" fill="none" stroke="{color}" stroke-width="1.4"/>'


def points_per_frame_svg(fig: dict) -> str:
    """Points per frame: one line over the frame index."""
    xs, ys = fig["frames"], fig["points_per_frame"]
    ax = _Axes((min(xs), max(xs)), (0, max(max(ys), 1)))
    return ax.svg(ax.frame("frame", "points") + _polyline(ax, xs, ys, RELIABLE_COLOR), "points per frame")


def coverage_svg(fig: dict) -> str:
    """Laser coverage: the share of analysed rows where the laser gave a point, per frame."""
    xs, ys = fig["frames"], [100.0 * c for c in fig["coverage"]]
    ax = _Axes((min(xs), max(xs)), (0, 100))
    return ax.svg(ax.frame("frame", "rows with a point (%)") + _polyline(ax, xs, ys, "#2ca02c"),
                  "laser coverage per frame")


def shift_svg(fig: dict) -> str:
    """The shift used per pair: reliable matches as dots, fallbacks to the standard shift as crosses.

    A fallback pair's measured peak (where there was one) is a faint ring, to show how far off it was.
    """
    xs = fig["frames"]
    dx, measured, reliable = fig["dx"], fig["measured_dx"], fig["reliable"]
    std = fig.get("standard_shift_px")
    values = [v for v in dx if v is not None] + [v for v in measured if v is not None]
    values += [std] if std is not None else []
    ax = _Axes((min(xs), max(xs)), (min(values), max(values)))
    out = [ax.frame("pair (frame k, k+1)", "shift dx (px)")]
    if std is not None:
        y = ax.y(std)
        out.append(f'<line x1="{ax.box[0]}" x2="{ax.box[2]}" y1="{y:.1f}" y2="{y:.1f}" stroke="#888" '
                   f'stroke-dasharray="5 4"><title>standard shift f tan(360/K) = {std:.2f} px</title></line>')
    for k, (a, b), v, m, ok, s in zip(xs, fig["pairs"], dx, measured, reliable, fig["score"]):
        x, y = ax.x(k), ax.y(v)
        tip = f"pair {a}-{b}: dx {v:.2f} px, score {s:.3f}, " + ("reliable" if ok else "fallback")
        if ok:
            out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="2.6" fill="{RELIABLE_COLOR}">'
                       f'<title>{esc(tip)}</title></circle>')
            continue
        if m is not None:
            out.append(f'<circle cx="{x:.1f}" cy="{ax.y(m):.1f}" r="2.6" fill="none" stroke="{FALLBACK_COLOR}" '
                       f'stroke-opacity="0.45"><title>{esc(f"pair {a}-{b}: measured {m:.2f} px, not trusted")}'
                       '</title></circle>')
        out.append(f'<path d="M{x - 3:.1f},{y - 3:.1f}l6,6m0,-6l-6,6" stroke="{FALLBACK_COLOR}" '
                   f'stroke-width="1.6"><title>{esc(tip)}</title></path>')
    return ax.svg("".join(out), "shift per pair")
