"""The registration's part of report.html: a top view of the positions and links, and the link table.

The top view is an inline SVG (no script: it opens offline like the rest of the page): each
position a dot at its registered head, its 1-sigma as a circle, each link a line coloured by its
residual after the pose graph (green under 5 mm, amber to 2 cm, red above; dashed grey: tried and
not kept). Text taken from inputs (file names) is escaped.
"""

from __future__ import annotations

from pathlib import Path

from lvlgpu.report.html import esc, fmt_num, table

GOOD_M, FAIR_M = 0.005, 0.02


def residual_colour(residual_m) -> str:
    """The link colour of a residual (metres); grey where there is none."""
    if residual_m is None:
        return "#9e9e9e"
    if residual_m <= GOOD_M:
        return "#2e7d32"
    if residual_m <= FAIR_M:
        return "#f9a825"
    return "#c62828"


def top_view_svg(doc: dict, *, width_px: int = 640) -> str:
    """The positions and links of a registration.json document, seen from above (x right, y up)."""
    heads = {k: inp["position_m"] for k, inp in enumerate(doc["inputs"]) if inp.get("position_m") is not None}
    if not heads:
        return ""
    xs = [p[0] for p in heads.values()]
    ys = [p[1] for p in heads.values()]
    pad = 1.0
    x0, x1, y0, y1 = min(xs) - pad, max(xs) + pad, min(ys) - pad, max(ys) + pad
    scale = width_px / max(x1 - x0, 1e-6)
    height_px = max(120, int((y1 - y0) * scale))

    def at(p):
        return (p[0] - x0) * scale, height_px - (p[1] - y0) * scale

    parts = []
    for link in doc.get("links", []):
        i, j = link["inputs"]
        if i not in heads or j not in heads:
            continue
        (ax, ay), (bx, by) = at(heads[i]), at(heads[j])
        colour = residual_colour(link.get("residual_m")) if link["kept"] else "#bdbdbd"
        dash = "" if link["kept"] else ' stroke-dasharray="4 3"'
        tip = (f"{i}-{j}: residual {fmt_num((link.get('residual_m') or 0) * 1000, 2)} mm"
               if link["kept"] else f"{i}-{j}: {link.get('reason') or 'not kept'}")
        parts.append(f'<line x1="{ax:.1f}" y1="{ay:.1f}" x2="{bx:.1f}" y2="{by:.1f}" stroke="{colour}" '
                     f'stroke-width="2.5"{dash}><title>{esc(tip)}</title></line>')
    for k, p in heads.items():
        x, y = at(p)
        inp = doc["inputs"][k]
        sigma = inp.get("sigma_m") or [0.0, 0.0, 0.0]
        r = max(3.0, scale * max(float(sigma[0] or 0), float(sigma[1] or 0)))
        name = Path(str(inp["path"])).name
        parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{r:.1f}" fill="none" stroke="#1565c0" stroke-width="1"/>'
                     f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="#1565c0"><title>{esc(name)}</title></circle>'
                     f'<text x="{x + 5:.1f}" y="{y - 5:.1f}" font-size="11">{esc(name)}</text>')
    bar_m = 1.0 if x1 - x0 < 20 else 5.0
    parts.append(f'<line x1="10" y1="{height_px - 10}" x2="{10 + bar_m * scale:.1f}" y2="{height_px - 10}" '
                 f'stroke="#000" stroke-width="2"/><text x="10" y="{height_px - 14}" font-size="11">'
                 f'{bar_m:g} m</text>')
    return (f'<svg class="top-view" xmlns="http://www.w3.org/2000/svg" width="{width_px}" height="{height_px}" '
            f'viewBox="0 0 {width_px} {height_px}">' + "".join(parts) + "</svg>")


def registration_section(doc: dict | None) -> str:
    """The section: top view, the link table, the warnings, per-position 1-sigma."""
    if not doc:
        return ""
    names = [Path(str(i["path"])).name for i in doc["inputs"]]
    rows, attrs = [], []
    for link in doc.get("links", []):
        i, j = link["inputs"]
        res = link.get("residual_m")
        rows.append([esc(f"{names[i]} - {names[j]}"), "yes" if link["kept"] else esc(link.get("reason") or "no"),
                     fmt_num(link.get("overlap"), 2), fmt_num((link.get("rmse_m") or 0) * 1000, 2),
                     fmt_num(link.get("strength"), 4), esc(" ".join(link.get("free") or [])),
                     "" if res is None else fmt_num(res * 1000, 2),
                     "" if link.get("residual_deg") is None else fmt_num(link["residual_deg"], 3)])
        attrs.append(f'class="link-row" style="color:{residual_colour(res) if link["kept"] else "#757575"}"')
    links = table(["link", "kept", "overlap", "RMSE mm", "strength", "left free", "residual mm", "residual deg"],
                  rows, numeric={2, 3, 4, 6, 7}, row_attrs=attrs)
    pos_rows = []
    for name, inp in zip(names, doc["inputs"]):
        sm, sd = inp.get("sigma_m"), inp.get("sigma_deg")
        pos_rows.append([esc(name), "yes" if inp.get("merged") else "no",
                         "" if not sm else esc(", ".join(fmt_num((v or 0) * 1000, 1) for v in sm)),
                         "" if not sd else esc(", ".join(fmt_num(v or 0, 3) for v in sd)),
                         esc(" ".join(inp.get("unconstrained") or []))])
    positions = table(["position", "merged", "1-sigma x, y, z mm", "1-sigma rx, ry, rz deg", "left to scan.toml"],
                      pos_rows)
    warnings = "".join(f"<li>{esc(w)}</li>" for w in doc.get("warnings", []))
    extra = ""
    check = doc.get("loop_check")
    if check:
        loops = ", ".join(f"{names[i]} - {names[j]}" for i, j in check["loop_links"])
        extra = ("<h3>The loops</h3><p>Solved again without the links that close loops (" + esc(loops)
                 + f"), the positions move by up to {fmt_num(check['max_shift_m'] * 1000, 1)} mm and "
                 f"{fmt_num(check['max_turn_deg'], 3)} deg: the drift the loops take out.</p>")
    return ('<section id="registration-section"><h2>Registration</h2>'
            f'<p class="note">{len(doc["inputs"])} positions, {doc.get("candidates", 0)} pairs tried, '
            f'{sum(1 for lk in doc.get("links", []) if lk["kept"])} kept; links coloured by their residual '
            f'after the pose graph (green up to {GOOD_M * 1000:g} mm, amber up to {FAIR_M * 1000:g} mm, red above; '
            'dashed: not kept); circles: 1-sigma of each position.</p>'
            + top_view_svg(doc) + "<h3>Links</h3>" + links + "<h3>Positions</h3>" + positions
            + (f"<h3>Warnings</h3><ul>{warnings}</ul>" if warnings else "") + extra + "</section>")


def registration_page(doc: dict, title: str) -> str:
    """report.html of ``lvlgpu register``: the registration section on a page of its own."""
    from lvlgpu.report.html import page

    return page(f"lvlgpu registration: {title}", f"<h1>{esc(title)}</h1>" + registration_section(doc))
