"""ROOT/report.html of ``lvlgpu batch``: every scan set's status, linking to its own report.

Built from the batch's summary (batch.json's object). Links are relative (``NAME/report.html``,
percent-encoded), so the folder can be moved or copied whole and still browsed from disk.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import quote

from lvlgpu.io.atomic import write_text_atomic
from lvlgpu.report.html import esc, flatten, fmt_num, key_values, page, table
from lvlgpu.report.page import REPORT_NAME

#: batch statuses as the index words them
STATUS_WORDS = {"ok": "done", "skipped": "skipped (finished earlier)", "failed": "failed",
                "interrupted": "interrupted (not run)"}


def write_batch_report(root: str | Path, summary: dict) -> Path:
    """Write ROOT/report.html (atomically) from the batch's summary; returns its path."""
    root = Path(root)
    path = root / REPORT_NAME
    write_text_atomic(path, batch_report_html(root, summary))
    return path


def report_link(root: Path, out_dir: str | Path) -> str | None:
    """The relative href of a scan set's report from ROOT/report.html, or None where it has none."""
    target = Path(out_dir) / REPORT_NAME
    if not target.is_file():
        return None
    rel = Path(os.path.relpath(target, root)).as_posix()
    return quote(rel, safe="/")


def batch_report_html(root: Path, summary: dict) -> str:
    """The index page's text (see :func:`write_batch_report`)."""
    from lvlgpu import __version__

    results = summary.get("scansets") or []
    totals = summary.get("totals") or {}
    rows, attrs = [], []
    for r in results:
        status = r.get("status", "?")
        # a failed scan set's folder may still hold an earlier report: not this run's, so no link
        href = report_link(root, r["out"]) if status in ("ok", "skipped") and r.get("out") else None
        name = esc(r.get("name", ""))
        rows.append([f'<a class="report-link" href="{esc(href)}">{name}</a>' if href else name,
                     f'<span class="status-{esc(status)}">{esc(STATUS_WORDS.get(status, status))}</span>',
                     fmt_num(r.get("frames")), fmt_num(r.get("points")), fmt_num(r.get("planes")),
                     fmt_num(r.get("wall_s"), 1) if status == "ok" else "-",
                     f'<div class="error">{esc(r["error"])}</div>' if r.get("error") else "",
                     f'<code>{esc(r.get("scanset", ""))}</code>'])
        attrs.append(f'class="scanset-row" data-status="{esc(status)}"')
    counts = ", ".join(f"{totals.get(s, 0)} {STATUS_WORDS[s].split(' ')[0]}" for s in STATUS_WORDS
                       if totals.get(s))
    interrupted = ('<p class="status-failed">The batch was interrupted: some scan sets did not run.</p>'
                   if summary.get("interrupted") else "")
    body = (f"<header><h1>Batch: {esc(root.name or root)}</h1><p class=\"muted\">{len(results)} scan sets"
            f"{': ' + esc(counts) if counts else ''} · {fmt_num(totals.get('wall_s'), 1)} s · "
            f"{esc(summary.get('mode', ''))} · lvlgpu {esc(summary.get('lvlgpu', __version__))}</p>"
            f"<p class=\"note\">root: <code>{esc(summary.get('root', root))}</code></p></header>{interrupted}"
            '<section id="scansets-section"><h2>Scan sets</h2>'
            + table(["scan set", "status", "frames", "points", "planes", "time (s)", "message", "input"],
                    rows, numeric={2, 3, 4, 5}, attrs='id="scansets-table"', row_attrs=attrs)
            + '<p class="note">A name links to that scan set\'s report.html. batch.json and batch.csv '
              "beside this page hold the same figures.</p></section>"
            + '<section id="totals-section"><h2>Totals</h2>' + key_values(flatten(totals))
            + "<h3>Settings</h3>" + key_values(flatten(summary.get("settings") or {})) + "</section>")
    return page(f"lvlgpu batch: {root.name}", body)
