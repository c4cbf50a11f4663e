"""OUT/report.html of one job (``lvlgpu run``, ``planes``, ``demo``, each scan set of ``batch``).

One self-contained page (CONVENTIONS.md, "Outputs"): the 3-D view (three.js, vendored, in the
page), the planes table with each plane's colour level image, the rangefinder's figures, the
timings, the settings and lvlgpu's version. It opens offline from disk. See docs/report.md.

The cloud is subsampled to :data:`POINT_BUDGET` points (an even random subsample, seeded, so the
same job gives the same page) and travels as base64 arrays: positions quantised to uint16 over the
subsample's box (steps of box / 65535: 0.15 mm over 10 m), colours as uint8.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np

from lvlgpu.backend import finite_rows
from lvlgpu.io.atomic import write_text_atomic
from lvlgpu.report.figures import coverage_svg, points_per_frame_svg, rangefinder_figures, shift_svg
from lvlgpu.report.html import (asset_text, b64, esc, flatten, fmt_num, import_map, key_values, page,
                                script_json, table)
from lvlgpu.report.registration import registration_section

REPORT_NAME = "report.html"
#: points drawn in the 3-D view at most (the page then stays near 4 MB of cloud data)
POINT_BUDGET = 300_000
#: the view's height cut at first: points above this share of the height range are hidden, as
#: preview.png leaves out a room's ceiling
DEFAULT_CUT = 0.85
_TIMING_KEYS = ("timings", "timings_s")


def write_report(out_dir: str | Path, summary: dict, *, cloud=None, planes=None,
                 title: str | None = None, point_budget: int = POINT_BUDGET, registration: dict | None = None,
                 mesh=None) -> Path:
    """Write ``out_dir``/report.html from a job's results and its summary.

    Args:
        out_dir: the job's output folder (planes' colour level images are read from its levels/).
        summary: the job's summary.json object (timings, settings, counts; "calibration" where
            the run used one).
        cloud: the cloud: anything with ``points`` (N, 3) and ``colors`` (N, 3) uint8 or None; a
            :class:`~lvlgpu.engine.cloud.CloudResult` also gives the rangefinder figures.
        planes: the :class:`~lvlgpu.planes.extract.PlanesResult`, or None.
        title: the page's heading (default: the input's file name).
        point_budget: points drawn at most.
        registration: a registration.json document: its top view and link table are shown.
        mesh: a :class:`~lvlgpu.mesh.MeshResult` (a turntable's closed meshes), drawn in the
            3-D view (decimated to :data:`lvlgpu.mesh.job.REPORT_TRIANGLES`).

    Returns:
        The path written (atomically).
    """
    out_dir = Path(out_dir)
    html = report_html(summary, cloud=cloud, planes=planes, title=title, point_budget=point_budget,
                       level_images=_level_images(out_dir, planes), floor_plan=_floor_plan(out_dir),
                       registration=registration, mesh=mesh)
    path = out_dir / REPORT_NAME
    write_text_atomic(path, html)
    return path


def report_html(summary: dict, *, cloud=None, planes=None, title: str | None = None,
                point_budget: int = POINT_BUDGET, level_images: dict[int, bytes] | None = None,
                floor_plan: tuple[bytes, dict] | None = None, registration: dict | None = None,
                mesh=None) -> str:
    """The page's text (see :func:`write_report`); ``level_images``: plane id -> PNG bytes;
    ``floor_plan``: floor-plan.svg's bytes and floor-plan.json's object, where written;
    ``registration``: registration.json's object (top view and link table)."""
    from lvlgpu import __version__

    records = [p.record for p in planes.planes] if planes is not None else []
    source = summary.get("scanset") or summary.get("cloud") or ""
    title = title or (Path(str(source)).name if source else "lvlgpu")
    figs = rangefinder_figures(cloud, steps=summary.get("frames")) if cloud is not None else None
    view = view_data(cloud, planes, point_budget=point_budget)
    if mesh is not None:
        view["mesh"] = mesh_view_data(mesh, np.asarray(view["origin"]))
    body = [
        _header(title, source, summary, __version__, view),
        _view_section(view),
        _mesh_section(view.get("mesh")),
        registration_section(registration),
        _planes_section(records, level_images or {}),
        _floor_plan_section(floor_plan),
        _rangefinder_section(figs, summary, cloud),
        _timings_section(summary),
        _settings_section(summary),
        f'<script type="application/json" id="report-data">{script_json(view)}</script>',
        f'<script type="module">{asset_text("view.js")}</script>',
    ]
    return page(f"lvlgpu report: {title}", "\n".join(body), head=import_map())


# ----------------------------------------------------------------------------------------------
# The 3-D view's data


def subsample(n: int, budget: int, seed: int = 0) -> np.ndarray:
    """Indices of an even random subsample of ``budget`` of ``n`` items (all when n <= budget), sorted."""
    if n <= budget:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, budget, replace=False))


def up_vector(planes) -> np.ndarray:
    """The scene's up in the cloud's coordinates: levelled z of the planes' rotation (z without planes)."""
    if planes is None or not planes.planes:
        return np.array([0.0, 0.0, 1.0])
    rot = planes.planes[0].record.get("rotation")  # the 3x3 level frame, where R(h, v) cannot say it
    if rot is None:
        from lvlgpu.levels import rotation_matrix

        rot = rotation_matrix(*planes.rotation_deg)
    up = np.asarray(rot, np.float64)[2]
    return up / np.linalg.norm(up)


def view_data(cloud, planes, *, point_budget: int = POINT_BUDGET, seed: int = 0) -> dict:
    """What view.js draws: the subsampled cloud (quantised) and each plane's mesh and outline rings.

    Coordinates are relative to ``origin`` (the view box's centre), so float32 keeps millimetres
    for a cloud far from its coordinate origin (a surveyed site, say).
    """
    from lvlgpu.render.preview import plane_color

    pts, cols, total = _finite_subsample(cloud, point_budget, seed)
    plane_list = [] if planes is None else planes.planes
    rings = [np.asarray(r, np.float64).reshape(-1, 3) for p in plane_list for r in p.record["boundary_m"]]
    # the box and height range leave out the 0.5 % extremes (stray returns); about 50 k of the
    # points estimate those percentiles well, ten times faster than all 300 k
    probe = pts[::max(1, len(pts) // 50_000)]
    stack = np.concatenate([probe, *rings]) if len(probe) or rings else np.zeros((1, 3))
    lo = np.percentile(probe, 0.5, axis=0) if len(probe) else stack.min(0)
    hi = np.percentile(probe, 99.5, axis=0) if len(probe) else stack.max(0) + (0 if rings else 1)
    if rings:
        rp = np.concatenate(rings)
        lo, hi = np.minimum(lo, rp.min(0)), np.maximum(hi, rp.max(0))
    origin = (lo + hi) / 2
    up = up_vector(planes)
    heights = (stack - origin) @ up
    return {"origin": origin.tolist(), "points_total": total,
            "view": {"up": up.tolist(), "box_min": (lo - origin).tolist(), "box_max": (hi - origin).tolist(),
                     "height_range": [float(np.percentile(heights, 0.5)), float(np.percentile(heights, 99.5))],
                     "default_cut": DEFAULT_CUT},
            "cloud": _quantised_cloud(pts - origin, cols) if len(pts) else None,
            "planes": [_plane_data(p, origin, plane_color(i)) for i, p in enumerate(plane_list)]}


def _finite_subsample(cloud, budget: int, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(points float64, colours uint8, finite points in all) of the cloud's drawn subsample."""
    if cloud is None or getattr(cloud, "points", None) is None:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), 0
    pts = np.asarray(cloud.points).reshape(-1, 3)
    cols = getattr(cloud, "colors", None)
    ok = finite_rows(pts)
    if not ok.all():
        pts, cols = pts[ok], None if cols is None else np.asarray(cols)[ok]
    sel = subsample(len(pts), budget, seed)
    cols = np.full((len(sel), 3), 110, np.uint8) if cols is None else np.asarray(cols, np.uint8)[sel]
    return pts[sel].astype(np.float64), cols, len(pts)


def _quantised_cloud(pts: np.ndarray, cols: np.ndarray) -> dict:
    lo, hi = pts.min(0), pts.max(0)
    span = np.maximum(hi - lo, 1e-9)
    q = np.rint((pts - lo) / span * 65535.0).astype("<u2")
    return {"count": int(len(pts)), "offset": lo.tolist(), "scale": span.tolist(),
            "positions_u16": b64(q.tobytes()), "colors_u8": b64(np.ascontiguousarray(cols).tobytes())}


def _plane_data(plane, origin: np.ndarray, color) -> dict:
    rec = plane.record
    data = {"id": int(rec["id"]), "color": list(color), "area_m2": float(rec["area_m2"]),
            "total_area_m2": float(rec["total_area_m2"]), "holes": int(rec["holes"]),
            "rings": [np.round(np.asarray(r, np.float64).reshape(-1, 3) - origin, 4).ravel().tolist()
                      for r in rec["boundary_m"]]}
    verts = getattr(plane, "vertices_m", None)
    tris = getattr(plane, "triangles", None)
    if verts is not None and tris is not None and len(tris):
        data["vertices_f32"] = b64((np.asarray(verts, np.float64) - origin).astype("<f4").tobytes())
        data["triangles_u32"] = b64(np.asarray(tris, "<u4").tobytes())
    return data


def mesh_view_data(mesh, origin: np.ndarray) -> dict:
    """The view's mesh: vertices float32 (relative to ``origin``), triangles uint32, colours
    uint8 (grey where the mesh has none), and each component's figures."""
    from lvlgpu.mesh.job import report_mesh

    v, t, c = report_mesh(mesh)
    c = np.full((len(v), 3), 190, np.uint8) if c is None else c
    comps = [{k: rec[k] for k in ("kind", "volume_m3", "area_m2", "closed")} for rec in mesh.to_json()["components"]]
    return {"vertices_f32": b64((np.asarray(v, np.float64) - origin).astype("<f4").tobytes()),
            "triangles_u32": b64(np.asarray(t, "<u4").tobytes()),
            "colors_u8": b64(np.ascontiguousarray(c, np.uint8).tobytes()),
            "triangles": int(len(t)), "components": comps}


def _level_images(out_dir: Path, planes) -> dict[int, bytes]:
    """Plane id -> the bytes of its colour level image (levels/plane-NNN/color.png), where written."""
    images = {}
    for p in [] if planes is None else planes.planes:
        rel = p.record.get("level_image")
        if not rel:
            continue
        png = (out_dir / rel).parent / "color.png"
        try:
            images[int(p.record["id"])] = png.read_bytes()
        except OSError:
            continue
    return images


def _floor_plan(out_dir: Path) -> tuple[bytes, dict] | None:
    """floor-plan.svg and floor-plan.json of the job, where it wrote them."""
    import json

    try:
        return ((out_dir / "floor-plan.svg").read_bytes(),
                json.loads((out_dir / "floor-plan.json").read_text("utf-8")))
    except (OSError, ValueError):
        return None


# ----------------------------------------------------------------------------------------------
# Sections


def _header(title: str, source, summary: dict, version: str, view: dict) -> str:
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    facts = []
    if summary.get("frames") is not None:
        size = summary.get("frame_size_px")
        facts.append(f"{fmt_num(summary['frames'])} frames" + (f" of {size[0]}×{size[1]} px" if size else ""))
    facts.append(f"{fmt_num(view['points_total'])} points")
    facts.append(f"{fmt_num(len(view['planes']))} planes")
    return (f"<header><h1>{esc(title)}</h1>"
            f"<p class=\"muted\">{' · '.join(facts)} · lvlgpu {esc(version)} · written {when}</p>"
            f"<p class=\"note\">input: <code>{esc(source)}</code></p></header>")


def _mesh_section(mesh: dict | None) -> str:
    """The mesh's components: kind, volume, area, closed (mesh.json's figures)."""
    if not mesh:
        return ""
    rows = [[str(i), c["kind"], "" if c["volume_m3"] is None else f"{c['volume_m3'] * 1e6:.2f}",
             f"{c['area_m2'] * 1e4:.2f}", "yes" if c["closed"] else "no"] for i, c in enumerate(mesh["components"])]
    return (f'<section id="mesh-section"><h2>Mesh</h2><p class="note">mesh.ply, mesh.stl and mesh.json: '
            f'{len(rows)} components, {fmt_num(mesh["triangles"])} triangles drawn in the 3-D view.</p>'
            + table(["#", "kind", "volume cm³", "area cm²", "closed"], rows) + "</section>")


def _view_section(view: dict) -> str:
    shown = view["cloud"]["count"] if view["cloud"] else 0
    note = (f"{fmt_num(shown)} of {fmt_num(view['points_total'])} points drawn "
            f"(at most {fmt_num(POINT_BUDGET)}, an even random subsample). " if view["points_total"] else "")
    mesh_box = ('<label><input type="checkbox" id="show-mesh" checked> mesh</label>\n'
                if view.get("mesh") else "")
    return f"""<section id="view-section"><h2>3-D view</h2>
<div class="controls">
{mesh_box}<label><input type="checkbox" id="show-cloud" checked> cloud</label>
<label><input type="checkbox" id="show-planes" checked> plane polygons</label>
<label>cut above <input type="range" id="cut" min="5" max="100" value="85"> <span id="cut-label"></span></label>
<label>point size <input type="range" id="point-size" min="1" max="8" value="3"></label>
<button type="button" id="reset-view">reset view</button>
<span id="plane-info" class="muted">click a plane polygon for its figures</span>
</div>
<div id="viewer"><div id="tip" hidden></div></div>
<p class="note">{note}Drag to orbit, right-drag or shift-drag to pan, wheel to zoom. The cut hides
what lies above a height (a room's ceiling); plane outlines stay. Plane colours as in preview.png
and planes.ply.</p></section>"""


def _planes_section(records: list[dict], images: dict[int, bytes]) -> str:
    from lvlgpu.render.preview import plane_color

    if not records:
        return '<section id="planes-section"><h2>Planes</h2><p>No planes found.</p></section>'
    rows, attrs = [], []
    for i, r in enumerate(records):
        pid = int(r["id"])
        rgb = plane_color(i)
        mean = r.get("color") or [0, 0, 0]
        img = images.get(pid)
        picture = (f'<img class="level-image" alt="colour level image of plane {pid}" '
                   f'src="data:image/png;base64,{b64(img)}">' if img else "-")
        normal = ", ".join(f"{float(v):+.4f}" for v in r["normal"])
        rows.append([f'<input type="checkbox" class="plane-toggle" data-plane="{pid}" checked '
                     f'aria-label="show plane {pid}">',
                     f'<span class="swatch" style="background:rgb({rgb[0]},{rgb[1]},{rgb[2]})"></span> {pid}',
                     fmt_num(float(r["area_m2"]), 2), fmt_num(float(r["total_area_m2"]), 2),
                     fmt_num(int(r["holes"])), f'<span class="mono">{normal}</span>',
                     fmt_num(float(r["offset_m"]), 3), fmt_num(1000 * float(r["rms_m"]), 1),
                     fmt_num(int(r.get("points", 0))), esc(r.get("axis", "-")),
                     f'<span class="swatch" style="background:rgb({int(mean[0])},{int(mean[1])},{int(mean[2])})">'
                     "</span>", picture])
        attrs.append(f'class="plane-row" data-plane="{pid}"')
    header = ["show", "id", "area (m²)", "total area (m²)", "holes", "normal", "offset (m)", "rms (mm)",
              "points", "axis", "mean colour", "colour level image"]
    total = sum(float(r["area_m2"]) for r in records)
    return (f'<section id="planes-section"><h2>Planes</h2><p class="note">{len(records)} planes, '
            f"{total:.2f} m² in all. A plane is normal · x = offset (planes.json); total area has its "
            "holes filled; holes are interior holes only.</p>"
            + table(header, rows, numeric={2, 3, 4, 6, 7, 8}, attrs='id="planes-table"', row_attrs=attrs)
            + "</section>")


def _floor_plan_section(floor_plan: tuple[bytes, dict] | None) -> str:
    """The plan (floor-plan.svg as an image: it carries no script) and its rooms and openings."""
    if floor_plan is None:
        return ""
    svg, doc = floor_plan
    rooms = [[fmt_num(k), fmt_num(float(r["area_m2"]), 2)] for k, r in enumerate(doc.get("rooms", []))]
    openings = [[fmt_num(int(o["wall"])), fmt_num(float(o["width_m"]), 3)] for o in doc.get("openings", [])]
    walls = doc.get("walls", [])
    two = sum(1 for w in walls if w.get("faces") == 2)
    return ('<section id="floor-plan-section"><h2>Floor plan</h2>'
            f'<p class="note">Cut {fmt_num(float(doc.get("cut_height_m", 0)), 2)} m above the floor found '
            f'({fmt_num(float(doc.get("floor_m", 0)), 3)} m along up): {len(walls)} walls ({two} with both faces '
            f'seen, drawn at their thickness), {len(openings)} openings (dashed), {len(rooms)} rooms'
            + (f', {len(doc["positions"])} scan positions (blue)' if doc.get("positions") else "")
            + ". floor-plan.svg, floor-plan.dxf and floor-plan.json hold the same plan.</p>"
            f'<img class="floor-plan" alt="floor plan" style="max-width:100%" '
            f'src="data:image/svg+xml;base64,{b64(svg)}">'
            '<div class="figures">' + table(["room", "area (m²)"], rooms, numeric={0, 1})
            + table(["wall", "opening width (m)"], openings, numeric={0, 1}) + "</div></section>")


def _rangefinder_section(figs: dict | None, summary: dict, cloud) -> str:
    head = '<section id="rangefinder-section"><h2>Rangefinder</h2>'
    if figs is None:
        cal = _calibration(summary, cloud) if "calibration" in summary else ""
        return (head + "<p>The input was a point cloud: no frames, so no rangefinder figures.</p>"
                + cal + "</section>")
    n = len(figs["reliable"])
    fallback = n - sum(figs["reliable"])
    std = figs.get("standard_shift_px")
    pts = figs["points_per_frame"]
    cov = figs["coverage"]
    figures = [
        ("points per frame", points_per_frame_svg(figs),
         f"Points per frame: {min(pts):,} to {max(pts):,}, {sum(pts) / max(len(pts), 1):,.0f} on average."),
        ("shift per pair", shift_svg(figs),
         f"The shift dx used for each pair of frames (k, k+1): {n - fallback} reliable matches (dots), "
         f"{fallback} fallbacks to the standard shift" + (f" f tan(360°/K) = {std:.2f} px (crosses, "
         "dashed line; a faint ring is the peak that was not trusted)." if std is not None else ".")),
        ("laser coverage", coverage_svg(figs),
         f"Laser coverage: the share of the {figs['rows_per_frame']:.0f} analysed rows per frame where the "
         f"laser line gave a point; {100 * sum(cov) / max(len(cov), 1):.1f} % on average."),
    ]
    body = "".join(f'<figure class="figure" id="figure-{name.replace(" ", "-")}">{svg}'
                   f"<figcaption>{esc(caption)}</figcaption></figure>" for name, svg, caption in figures)
    return (head + f'<div class="figures">{body}</div>' + _mount_and_colours(cloud)
            + _calibration(summary, cloud) + "</section>")


def _mount_and_colours(cloud) -> str:
    """The mount, the working volume's drop and where the colours came from (issue 22)."""
    stats = getattr(cloud, "stats", None) or {}
    counts = stats.get("counts", {})
    sources = counts.get("colour_sources")
    if not sources:
        return ""
    mount = stats.get("mount", "head")
    parts = [f"Mount: {mount}" + (" (the table turns under the still camera; the cloud is in the "
                                  "table's frame, the turn is the stepper's)." if mount == "turntable" else ".")]
    if "background_points_dropped" in counts:
        vol = counts.get("working_volume", {})
        parts.append(f"{counts['background_points_dropped']:,} background points outside the working volume "
                     f"(radius {vol.get('radius_m', 0):g} m, height {vol.get('height_m', 0):g} m) dropped.")
    names = {"next": "the next frame", "previous": "the previous frame",
             "nearest_clear": "the nearest frame clear of the stripe", "under_glow": "under the stripe's glow",
             "laser": "the laser's own colour (no texture pass)", "none": "uncoloured"}
    parts.append("Colours: " + ", ".join(f"{sources.get(k, 0):,} {v}" for k, v in names.items()
                                         if sources.get(k)) + ".")
    if counts.get("stripe_clearance_px") is not None:
        parts.append(f"Stripe clearance measured: {counts['stripe_clearance_px']:g} px.")
    if counts.get("stripe_gap_rows"):
        parts.append(f"{counts['stripe_gap_rows']:,} rows where the stripe vanished (dark surfaces), "
                     "counted, not filled in.")
    return '<p id="mount-and-colours">' + esc(" ".join(parts)) + "</p>"


def _calibration(summary: dict, cloud) -> str:
    stats = getattr(cloud, "stats", None) or {}
    cal = summary.get("calibration", stats.get("calibration"))
    head = "<h3>Calibration</h3>"
    if cal is None or (isinstance(cal, dict) and cal.get("source") == "ideal"):
        # the pipeline records the ideal model as source "ideal" with its digest
        return head + ("<p>None: the ideal head of scan.toml (no <code>[calibration]</code> table; "
                       "CONVENTIONS.md, \"Calibrated devices\").</p>"
                       + (key_values(flatten(cal)) if cal is not None else ""))
    if isinstance(cal, dict):
        return head + key_values(flatten(cal))
    return head + f'<p class="mono">{esc(cal)}</p>'


def _timings_section(summary: dict) -> str:
    timings = next((summary[k] for k in _TIMING_KEYS if isinstance(summary.get(k), dict)), {})
    rows = [(k, float(v)) for k, v in timings.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    if not rows:
        return ""
    bars = [v for k, v in rows if not k.endswith("overlap")]
    longest = max(bars, default=1.0) or 1.0
    cells = [[esc(k), fmt_num(v, 3), "" if k.endswith("overlap") else
              f'<span class="bar" style="width:{max(1, round(200 * v / longest))}px"></span>'] for k, v in rows]
    return ('<section id="timings-section"><h2>Timings</h2><p class="note">Seconds per stage. '
            "<code>cloud.*</code> stages are summed over the compute threads; overlap is the share of frame "
            "decoding hidden behind compute (0 to 1). The page's own writing is not in it.</p>"
            + table(["stage", "value", ""], cells, numeric={1}) + "</section>")


def _settings_section(summary: dict) -> str:
    settings = summary.get("settings") or {}
    skip = {"settings", "calibration", *_TIMING_KEYS}
    details = [(k, v) for k, v in flatten({k: v for k, v in summary.items() if k not in skip})]
    return ('<section id="settings-section"><h2>Settings</h2>' + key_values(flatten(settings))
            + "<h3>Run</h3>" + key_values(details) + "</section>")
