"""The rangefinder's per-chunk kernels: frames (arrays) in, points, colours and shifts out.

:class:`ChunkWork` is the compute of one chunk of frames, on the chosen backend and device (B
frames, B pairs; the engine, :mod:`lvlgpu.engine.cloud`, reads the frames, feeds the chunks and
merges what comes back):

1. laser line: :func:`lvlgpu.rangefinder.laser.detect_laser`,
2. shift of each pair (k, k + 1): :func:`lvlgpu.rangefinder.shift.estimate_shifts` on the grey
   match crop only (the template and its search window),
3. triangulation: the laser pixel undistorted, its ray cut with the laser plane and placed by the
   frame's head pose (:func:`lvlgpu.rangefinder.camera_model.pixels_to_world`; the camera model
   of ``--calibration``, of scan.toml's [calibration] table, or the ideal one, which is
   ``--geometry exact``); ``--geometry paper``: :func:`lvlgpu.rangefinder.triangulate.triangulate`,
4. colour from frame k + 1: by reprojection through the same camera model, or by shift, for
   every (frame, row) of the chunk; :meth:`ChunkWork.colour_from_previous` colours the points of
   a piece's first frame from the frame before it, which the engine's reader kept.

The frames go to the device once per chunk; what comes back is the (B, H) laser columns, the
(B, H, 3) points and colours and the small match surfaces. On jax every stage is jit-compiled and
the last chunk is padded with all-zero frames to the chunk size, so a scan set compiles one
program per stage, whatever its K.
"""

from __future__ import annotations

import functools
import time

import numpy as np

from lvlgpu.backend import array_device
from lvlgpu.rangefinder.camera_model import CameraModel, pixels_to_world
from lvlgpu.rangefinder.clear import FILL_ROWS, clear_colours, fill_rows, stripe_clearance
from lvlgpu.rangefinder.colour import (SOURCE_LASER, SOURCE_NONE, apply_gamma, bilinear_sample,
                                      colour_by_reprojection, colour_by_shift,
                                      colour_next_or_previous, inside_image, project_points)
from lvlgpu.rangefinder.laser import LaserLine, default_max_width, detect_laser, laser_columns, sample_rows
from lvlgpu.rangefinder.shift import (ShiftResult, estimate_shifts, match_crop, match_geometry,
                                      searchable_geometry, shift_grey, standard_shift)
from lvlgpu.rangefinder.triangulate import triangulate

__all__ = ["SHIFT_FIELDS", "ChunkWork"]


class ChunkWork:
    """The per-chunk compute of :func:`lvlgpu.engine.cloud.scan_to_cloud`, callable from any thread.

    ``work(frames, k0, k1) -> (part, shifts, timings)`` for frames at positions k0..k1-1 of the
    processed range (``frames`` holds them and the next frame): laser line, shift of each pair,
    triangulation and colour, all on the backend; ``part`` holds the chunk's points, colours and
    per-point extras, ``timings`` its seconds per stage.

    Args:
        config: the scan set's ScanSetConfig (nominal camera, laser, head position).
        calibration: the camera model in force (:func:`lvlgpu.engine.cloud.calibration_in_force`).
        settings: the CloudSettings; be: the backend.
        shape: (H, W) of the frames; angles_rad: (K,) the head angle of every frame of the turn.
        chunk: frames per chunk; first: the first frame processed; fixed_shapes: pad the last
            chunk to ``chunk`` frames (jax: one compiled program per scan shape).
    """

    def __init__(self, config, calibration, settings, be, *, shape, angles_rad, chunk, first,
                 fixed_shapes):
        cam, las, scan = config.camera, config.laser, config.scan
        h, w = shape
        self.settings, self.be, self.chunk, self.first = settings, be, chunk, first
        self.fixed_shapes, self.shape, self.laser_color = fixed_shapes, (h, w), las.color
        self.calibration = calibration
        model = CameraModel.from_calibration(calibration)
        self.model = model
        # a turntable is the head seen from the object (CONVENTIONS.md, "Turntables"): the table
        # frame's point is R_z(-phi) M (X - head_center_m), the head's pose at -phi with P = 0
        self.turntable = scan.mount == "turntable"
        position_m = (0.0, 0.0, 0.0) if self.turntable else scan.position_m
        self.f_px, self.cx, self.cy, self.position_m = model.fx, model.cx, model.cy, position_m
        self.angles = -np.asarray(angles_rad) if self.turntable else np.asarray(angles_rad)
        # the pose angle's step from frame to frame: a turntable turning ccw (phi increasing) moves
        # the head seen from the object by -360/K; [scan] turn = "cw" reverses both
        self.pose_step_sign = -scan.turn_sign if self.turntable else scan.turn_sign
        self.expected = standard_shift(cam.f_px, len(self.angles))
        self.rows = sample_rows(h, settings.points_per_frame)
        self.row_sel = None if settings.points_per_frame is None else self.rows
        position = _hashable(position_m)
        if settings.geometry == "paper":  # the paper's formula with the nominal camera, as published
            self.place = _placer(be, "paper", baseline_m=las.baseline_m, f_px=cam.f_px, cx=cam.cx,
                                 cy=cam.cy, position_m=position)
        else:
            self.place = _model_placer(be, model, position, h)
        self.colour = _grid_colourer(be, settings.colour, float(settings.gamma), f_px=model.fx,
                                     cx=model.cx, cy=model.cy, position_m=position, model=model)
        self.grey = None
        # frames too small to be searched for the standard shift (a coarse scan) use it as given
        self.unsearchable = (settings.shift != "fixed" and not self.turntable
                             and searchable_geometry((h, w), self.expected) is None)
        # a turntable's turn is the stepper's: the image shift of a still wall says nothing of it
        # a head turning cw moves the scene towards -u: the search looks for +Delta only, so the
        # standard shift (with the turn's sign, colour_dx) stands in for it
        if settings.shift != "fixed" and not self.unsearchable and not self.turntable \
                and scan.turn_sign > 0:
            crop = match_crop(match_geometry((h, w), expected_dx=self.expected), (h, w))
            self.grey = _grey_fn(be, las.color, crop)
        self.max_width = default_max_width(w)
        self.clearance = None  # px, the scan's (measure_clearance); None: each chunk measures its own
        self.no_texture = False  # dark frames, no texture pass (check_texture)
        self.clear_search = True  # search frames clear of the stripe (off: the next frame is, always)
        self._clearance_set = None  # measure_in_first_chunk's event: set once chunk 0 measured
        # a head's stripe lies right of cx; a turntable's laser crosses the optical axis at the
        # table, so its stripe shows on both sides
        self.c0 = 0 if self.turntable else laser_columns(model.cx, w)

    def __call__(self, frames: np.ndarray, k0: int, k1: int):
        if self._clearance_set is None or k0 > 0:
            return self._work(frames, k0, k1)
        try:
            return self._work(frames, k0, k1)
        finally:  # whatever happened: the other chunks never wait for a chunk that failed
            self._clearance_set.set()

    def measure_in_first_chunk(self) -> None:
        """Measure the scan's clearance in the first chunk's work, from the stripe it finds on
        frames 0 and 1 anyway (a head's check: no detection of its own, nothing on the main
        thread, issue 23). Every later chunk waits for it before its colours; the first chunk
        never waits, so chunks may run on any number of threads in any order after it starts."""
        import threading

        self._clearance_set = threading.Event()

    def _work(self, frames: np.ndarray, k0: int, k1: int):
        be, settings, expected = self.be, self.settings, self.expected
        h, w = self.shape
        n = k1 - k0
        b = self.chunk if self.fixed_shapes else n
        t = {}
        t1 = time.perf_counter()
        # layout: the chunk's n frames, b - n all-zero frames (find nothing), the next frame;
        # frame k's pair and colours are in image nxt[k] (padding pairs with itself)
        host = frames  # the chunk's n frames and the next one, for the clear-frame colours
        if b > n:
            frames = np.concatenate([frames[:n], np.zeros((b - n,) + frames.shape[1:], np.uint8),
                                     frames[n:]])
        nxt = np.arange(1, b + 1)
        nxt[n - 1] = b
        nxt[n:] = np.arange(n, b)
        ang = np.zeros(b)
        ang[:n] = self.angles[self.first + k0:self.first + k1]
        dev = be.asarray(frames)  # the frames' only trip to the device
        c0 = self.c0
        found = detect_laser(dev[:b, :, c0:], color=self.laser_color, rows=self.row_sel,
                             max_width=self.max_width)
        line = LaserLine(found.u + c0, found.strength, found.width, found.saturated)
        t2 = time.perf_counter()
        t["laser"] = t2 - t1
        if self.grey is None:  # --shift fixed, or frames that cannot be searched
            sh = ShiftResult(dx=np.full(b, expected), dy=np.zeros(b), score=np.full(b, np.nan),
                             reliable=np.zeros(b, bool), measured_dx=np.full(b, np.nan),
                             psr=np.full(b, np.nan))
        else:
            sh = estimate_shifts(self.grey(dev), expected_dx=expected, method=settings.shift,
                                 pairs=(np.arange(b), nxt), frame_shape=(h, w), f_px=self.f_px,
                                 to_numpy=be.to_numpy)
        sh = ShiftResult(**{name: getattr(sh, name)[:n] for name in SHIFT_FIELDS})
        t3 = time.perf_counter()
        t["shift"] = t3 - t2
        pts, failed = self.place(line.u, be.asarray(ang.astype(np.float32)))
        t4 = time.perf_counter()
        t["triangulate"] = t4 - t3
        dx = np.full(b, self.colour_dx(expected))
        dx[:n] = self.colour_dx(sh.dx)
        cols, source = self.colour(dev, line.u, pts, nxt, dx, ang, b=b, h=h)
        u_h = be.to_numpy(line.u)[:n]
        pts_h, cols_h = be.to_numpy(pts)[:n], be.to_numpy(cols)[:n]
        fi, ri = np.nonzero(np.isfinite(u_h) & np.all(np.isfinite(pts_h), axis=2))
        points, colors = pts_h[fi, ri].astype(np.float32), cols_h[fi, ri]
        src = be.to_numpy(source)[:n][fi, ri].astype(np.uint8)
        if self._clearance_set is not None:
            if k0 == 0:
                m = min(2, n)  # frames 0 and 1 (a chunk of one frame: frame 0)
                self._set_clearance(stripe_clearance(host[:m], u_h[:m]))
            else:
                self._clearance_set.wait()
        if self.no_texture:  # dark frames: the stripe's own colour, marked as such
            colors, src = laser_colours(host, u_h, fi, ri), np.full(len(fi), SOURCE_LASER, np.uint8)
        elif settings.colour == "reproject" and len(fi) and self.clear_search:
            clearance = self.clearance if self.clearance is not None else stripe_clearance(host[:n], u_h)
            colors, src = self._clear_colours(host, u_h, points, fi, colors, src, ang[:n], dx[:n],
                                              clearance)
        part = {"points": points, "colors": colors,
                "frame": (fi + self.first + k0).astype(np.int32), "row": ri.astype(np.int32),
                "ppx": (u_h[fi, ri] - self.cx).astype(np.float32),
                "reliable": sh.reliable[fi].astype(np.uint8),
                "colour_source": src,
                "_no_previous": fi == 0}  # the first frame: the engine has its previous frame
        if self.turntable and settings.colour == "reproject" and self.clear_search:
            part["_stripes"] = u_h.astype(np.float32)  # the second pass's clear test (engine)
        t["stripe_gap_rows"] = stripe_gap_rows(u_h[:, self.rows])
        t["colour"] = time.perf_counter() - t4
        # laser pixels the lens model could not invert (reported, never placed)
        t["undistort_failed"] = 0 if failed is None else int(be.to_numpy(failed)[:n].sum())
        return part, sh, t

    def check_texture(self, frames: np.ndarray) -> bool:
        """Whether the scan has no texture pass: its frames (a sample (N, H, W, 3)) are dark
        exposures where only the stripe shows (FabScan's). Its points then take the stripe's own
        colour, marked "laser" (:data:`SOURCE_LASER`), never a colour made up from the dark."""
        grey = frames[:, ::4, ::4].max(axis=3)
        self.no_texture = bool(np.percentile(grey, DARK_PERCENTILE) < DARK_LEVEL)
        return self.no_texture

    def measure_clearance(self, frames: np.ndarray) -> float:
        """The stripe's clearance (:func:`lvlgpu.rangefinder.clear.stripe_clearance`) on a sample
        of the scan's frames (N, H, W, 3), kept for every chunk: the same whatever the chunks (a
        turntable's, on frames spread over the turn)."""
        rows = self.row_sel
        found = detect_laser(frames[:, :, self.c0:], color=self.laser_color, rows=rows,
                             max_width=self.max_width)
        return self._set_clearance(stripe_clearance(frames, np.asarray(found.u) + self.c0))

    def _set_clearance(self, clearance: float) -> float:
        self.clearance = clearance
        # a head that turns the scene by more than twice the glow a step leaves every point clear
        # in the next frame: the paper's rule as it is, no search (the 2-degree head: 32 px a step)
        self.clear_search = self.turntable or self.expected <= 2 * self.clearance + 2
        return self.clearance

    def colour_dx(self, dx):
        """The shift the colour kernels step by: the measured one on a head; on a turntable the
        table's nominal turn, which moves the pose angle -360/K (phi_k + atan(dx / f) = -phi_k+1)."""
        if self.turntable or self.pose_step_sign < 0:
            return self.pose_step_sign * np.abs(np.full_like(np.asarray(dx, np.float64), self.expected))
        return dx

    def _clear_colours(self, host, u_h, points, fi, colors, src, ang, dx, clearance):
        """Recolour the chunk's points from the nearest frame where they lie clear of the stripe
        (:mod:`lvlgpu.rangefinder.clear`); where none is, from the frame where they lay farthest
        from it, counted as under the glow."""
        n = len(ang)
        # the images' angles relative to each other, by the same steps as the next-frame rule
        steps = np.arctan(np.asarray(dx, np.float64) / self.f_px)
        image_phi = np.concatenate([[0.0], np.cumsum(steps)])  # (n + 1,): the next frame last
        nxt = detect_laser(host[n:n + 1, :, self.c0:], color=self.laser_color, rows=self.row_sel,
                           max_width=self.max_width)  # the next frame's own stripe
        # a row where the stripe vanished (a black square, a marker) still has it nearby: the
        # nearest row's stripe stands in for it in the clearance test, never for a point
        stripes = fill_rows(np.concatenate([u_h, np.asarray(nxt.u) + self.c0]), FILL_ROWS)
        got, got_src, _ = clear_colours(host[:n + 1], stripes, points, fi, image_phi,
                                        model=self.model, position_m=self.position_m,
                                        clearance=clearance, gamma=float(self.settings.gamma),
                                        phi_shift=(ang - image_phi[:n])[fi])
        found = got_src != SOURCE_NONE  # clear, or the least glowing frame (SOURCE_GLOW)
        colors = np.where(found[:, None], got, colors)
        src = np.where(found, got_src, src).astype(np.uint8)
        return colors, src

    def colour_from_previous(self, prev: np.ndarray, points, ppx, rows, *, k: int, dx_prev: float):
        """Colours of frame k's points from frame k - 1, for the points that leave frame k + 1
        and whose piece did not hold frame k - 1.

        Args:
            prev: (1, H, W, 3) uint8, frame k - 1.
            points, ppx, rows: those points' (n, 3) positions, u - cx and rows.
            k: their frame; dx_prev: the shift of the pair (k - 1, k).

        Returns:
            (n, 3) uint8 colours and (n,) bool, True where the point lands inside frame k - 1
            (the others keep their colour).
        """
        dx_prev = float(self.colour_dx(dx_prev))
        if self.settings.colour == "shift":
            x = (ppx + np.float32(self.cx)) - np.float32(dx_prev)
            y = rows.astype(np.float32)
        else:
            angle = np.float32(self.angles[k] - np.arctan(dx_prev / self.f_px))
            x, y = project_points(points, angles_rad=np.array([angle]), index=np.zeros(len(points), np.int32),
                                  f_px=self.f_px, cx=self.cx, cy=self.cy, position_m=self.position_m,
                                  model=self.model)
        inside = inside_image(x, y, width=prev.shape[2], height=prev.shape[1])
        colors = np.zeros((len(points), 3), np.uint8)
        if inside.any():
            colors[inside] = apply_gamma(bilinear_sample(prev, np.zeros(int(inside.sum()), np.int32),
                                                         x[inside], y[inside]), gamma=float(self.settings.gamma))
        return colors, inside


SHIFT_FIELDS = ("dx", "dy", "score", "reliable", "measured_dx", "psr")
DARK_PERCENTILE, DARK_LEVEL = 95.0, 20  # frames whose 95th percentile is this dark show only the stripe


def laser_colours(frames: np.ndarray, u: np.ndarray, fi: np.ndarray, ri: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: the colour of each point's own frame at its stripe centre (frames (B, H, W, 3),
    u (B, H) columns, fi / ri the points' frame and row): what the camera saw of the laser there."""
    if not len(fi):
        return np.zeros((0, 3), np.uint8)
    col = np.clip(np.rint(u[fi, ri]).astype(np.int64), 0, frames.shape[2] - 1)
    return frames[fi, ri, col]


def stripe_gap_rows(u: np.ndarray) -> int:
    """Rows without a stripe between a frame's first and last stripe rows (the stripe vanished
    there: black squares, markers, a dark surface): counted, never filled in. u: (B, R)."""
    found = np.isfinite(u)
    has = found.any(axis=1)
    if not has.any():
        return 0
    r = found.shape[1]
    first = np.argmax(found, axis=1)
    last = r - 1 - np.argmax(found[:, ::-1], axis=1)
    return int(((last - first + 1) - found.sum(axis=1))[has].sum())


@functools.lru_cache(maxsize=16)
def _grid_colourer(be, mode, gamma, *, f_px, cx, cy, position_m, model=None):
    """Colours of every (frame, row) of a chunk, computed on the device (jit on jax).

    Returns ``fn(images, u, points, nxt, dx, angles, *, b, h) -> ((b, h, 3) uint8, (b, h) uint8
    colour source)``: images (b + 1, H, W, 3) on the device; u (b, h) and points (b, h, 3) on the
    device (NaN where no laser: those rows get a colour that the caller drops); nxt (b,) the
    image holding frame k's next frame; dx (b,) the shift of each pair and angles (b,) the head
    angle of each frame, on the host. A point takes its colour from its next frame where it lands
    inside it, else from its previous frame (image k - 1; the chunk's first frame has none here:
    the engine keeps it for :meth:`ChunkWork.colour_from_previous`), else none
    (:func:`lvlgpu.rangefinder.colour.colour_next_or_previous`).
    """
    def grid(images, u, points, index, per_image, prev_index, prev_per_image, rows):
        b, h = u.shape
        xp = be.xp
        if mode == "shift":
            uu = xp.reshape(xp.where(xp.isnan(u), cx, u), (-1,))
            nxt_xy = uu + xp.take(per_image, index, axis=0), rows
            prev_xy = uu - xp.take(prev_per_image, prev_index, axis=0), rows
        else:
            pts = xp.reshape(points, (-1, 3))
            kw = dict(f_px=f_px, cx=cx, cy=cy, position_m=position_m, model=model)
            nxt_xy = project_points(pts, angles_rad=per_image, index=index, **kw)
            prev_xy = project_points(pts, angles_rad=prev_per_image, index=prev_index, **kw)
        out, source = colour_next_or_previous(images, next_index=index, next_xy=nxt_xy,
                                              prev_index=prev_index, prev_xy=prev_xy, gamma=gamma)
        return xp.reshape(out, (b, h, 3)), xp.reshape(source, (b, h))

    compiled = be.jit(grid)

    def run(images, u, points, nxt, dx, angles, *, b, h):
        per_image = np.zeros(b + 1, np.float32)
        # eq. 10 samples at u + dx; reprojection at the next frame's angle phi_k + atan(dx / f)
        per_image[nxt] = dx if mode == "shift" else angles + np.arctan(dx / f_px)
        # frame k's previous frame is image k - 1 (shifted by dx[k - 1]); frame 0's is not here
        prev_per_image = np.full(b + 1, np.nan, np.float32)
        prev_per_image[:b - 1] = dx[:-1] if mode == "shift" else angles[1:] - np.arctan(dx[:-1] / f_px)
        prev = np.concatenate([[b], np.arange(b - 1)])
        index = np.repeat(nxt, h).astype(np.int32)
        prev_index = np.repeat(prev, h).astype(np.int32)
        rows = np.tile(np.arange(h, dtype=np.float32), b)
        return compiled(images, u, points, be.asarray(index), be.asarray(per_image),
                        be.asarray(prev_index), be.asarray(prev_per_image), be.asarray(rows))

    return run


def _placer(be, geometry, **kw):
    """triangulate() bound to the scan's camera, jit-compiled on jax (one program per camera)."""
    return _placer_cached(be, geometry, tuple(sorted((k, _hashable(v)) for k, v in kw.items())))


def _hashable(v):
    return tuple(float(x) for x in v) if isinstance(v, (list, tuple, np.ndarray)) else v


@functools.lru_cache(maxsize=16)
def _placer_cached(be, geometry, items):
    fn = functools.partial(_place_fn, geometry=geometry, **dict(items))
    return be.jit(fn)


@functools.lru_cache(maxsize=16)
def _grey_fn(be, color, crop):
    """shift_grey of the match crop, jit-compiled on jax; kept across scan sets (a new jax.jit
    wrapper would compile again)."""
    return be.jit(functools.partial(shift_grey, laser_color=color, crop=crop))


def _place_fn(u, angles, *, geometry, f_px, cx, cy, baseline_m, position_m):
    return triangulate(u, angles_rad=angles, f_px=f_px, cx=cx, cy=cy, baseline_m=baseline_m,
                       position_m=position_m, geometry=geometry), None


@functools.lru_cache(maxsize=16)
def _model_placer(be, model, position_m, height):
    """pixels_to_world bound to the scan's camera model and rows, jit-compiled on jax."""
    rows = np.arange(height, dtype=np.float32)

    def place(u, angles):
        return pixels_to_world(u, be.xp.asarray(rows, device=array_device(u)), angles, model,
                               position_m)

    return be.jit(place)


def _colour(be, settings, next_frames, fi, ri, u_pts, pts, sh, angles, *, f_px, cx, cy, position_m):
    if len(fi) == 0:
        return np.zeros((0, 3), np.uint8)
    nf = be.asarray(next_frames)
    idx = be.asarray(fi.astype(np.int32))
    if settings.colour == "shift":
        out = colour_by_shift(nf, idx, be.asarray(u_pts.astype(np.float32)),
                              be.asarray(ri.astype(np.float32)), dx=be.asarray(sh.dx.astype(np.float32)),
                              gamma=settings.gamma)
    else:
        nxt = angles + np.arctan(sh.dx / f_px)
        out = colour_by_reprojection(nf, idx, be.asarray(pts.astype(np.float32)),
                                     next_angles_rad=be.asarray(nxt.astype(np.float32)), f_px=f_px,
                                     cx=cx, cy=cy, position_m=position_m, gamma=settings.gamma)
    return be.to_numpy(out)
