"""report.html: the job's page and the batch's index, checked as files and in headless Chromium.

The page's figures are compared with the job's own outputs (cloud.ply, planes.json,
summary.json), not with the page code's own arithmetic. The browser tests load the pages from
file:// in Debian's chromium (SwiftShader WebGL) and skip, saying why, where it is not installed.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import cv2
import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.io.clouds import read_cloud
from lvlgpu.report import POINT_BUDGET, REPORT_NAME, report_html
from lvlgpu.report.browser import find_chromium, load_page
from lvlgpu.report.figures import FALLBACK_COLOR, RELIABLE_COLOR
from lvlgpu.report.page import view_data

# a scan set name that is markup if anyone forgets to escape it (no "/": it is a folder name)
EVIL = "room \"<script>window.pwned=1<script-<!--&amp;'"
BROKEN = "broken<script>window.pwned=2<"
READY = "window.lvlgpuReport && (window.lvlgpuReport.ready || window.lvlgpuReport.error)"


class _Page(HTMLParser):
    """The parts of a report page the tests read: rows, links, the data JSON, the SVG marks."""

    def __init__(self, text: str):
        super().__init__()
        self.rows: list[dict] = []
        self.links: list[str] = []
        self.scripts: dict[str, str] = {}
        self.marks: list[tuple[str, dict]] = []
        self.text: list[str] = []
        self._script = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "tr" and "class" in a:
            self.rows.append(a)
        elif tag == "a" and "href" in a:
            self.links.append(a["href"])
        elif tag == "script":
            self._script = a.get("id") or a.get("type") or "inline"
            self.scripts.setdefault(self._script, "")
        elif tag in ("circle", "path", "line"):
            self.marks.append((tag, a))

    def handle_endtag(self, tag):
        if tag == "script":
            self._script = None

    def handle_data(self, data):
        if self._script is not None:
            self.scripts[self._script] += data
        else:
            self.text.append(data)


def _decoded_cloud(view: dict) -> tuple[np.ndarray, np.ndarray]:
    c = view["cloud"]
    q = np.frombuffer(base64.b64decode(c["positions_u16"]), "<u2").reshape(-1, 3).astype(np.float64)
    pts = q / 65535.0 * np.array(c["scale"]) + np.array(c["offset"]) + np.array(view["origin"])
    cols = np.frombuffer(base64.b64decode(c["colors_u8"]), np.uint8).reshape(-1, 3)
    return pts, cols


@pytest.fixture(scope="module")
def run_out(small_scan, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "run"
    assert main(["-q", "run", str(small_scan.root), "-o", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def batch_root(small_scan, tmp_path_factory):
    """A batch of two scan sets: EVIL (a good scan) and BROKEN (a truncated frame)."""
    camp = tmp_path_factory.mktemp("campaign")
    shutil.copytree(small_scan.root, camp / EVIL)
    shutil.copytree(small_scan.root, camp / BROKEN)
    frame = camp / BROKEN / "frames" / "000005.png"
    frame.write_bytes(frame.read_bytes()[:200])
    root = camp.parent / (camp.name + "-out")
    assert main(["-q", "batch", str(camp), "-o", str(root)]) == 1
    return camp, root


# ----------------------------------------------------------------------------------------------
# The job's page, as a file


def test_run_report_holds_the_planes_and_the_cloud_of_the_outputs(run_out):
    page = _Page((run_out / REPORT_NAME).read_text("utf-8"))
    planes = json.loads((run_out / "planes.json").read_text())["planes"]
    rows = [r for r in page.rows if r.get("class") == "plane-row"]
    assert [int(r["data-plane"]) for r in rows] == [p["id"] for p in planes] and planes
    view = json.loads(page.scripts["report-data"])
    assert [p["id"] for p in view["planes"]] == [p["id"] for p in planes]
    for shown, rec in zip(view["planes"], planes):
        assert shown["area_m2"] == rec["area_m2"] and shown["holes"] == rec["holes"]
        assert len(shown["rings"]) == len(rec["boundary_m"])
    # every drawn point is a point of cloud.ply with its colour, to the uint16 quantisation step
    cloud = read_cloud(run_out / "cloud.ply")
    pts, cols = _decoded_cloud(view)
    assert len(pts) == len(cloud.points) <= POINT_BUDGET  # a small scan: all of them
    step = np.array(view["cloud"]["scale"]) / 65535.0
    assert np.all(np.abs(pts - cloud.points) <= step / 2 + 1e-6)
    assert np.array_equal(cols, cloud.colors)
    # one colour level image per plane, the bytes of levels/plane-NNN/color.png
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', (run_out / REPORT_NAME).read_text())
    assert [base64.b64decode(b) for b in images] == [
        (run_out / p["level_image"]).parent.joinpath("color.png").read_bytes() for p in planes]


def test_run_report_shift_plot_marks_the_reliable_and_fallback_pairs(run_out):
    page = _Page((run_out / REPORT_NAME).read_text("utf-8"))
    counts = json.loads((run_out / "summary.json").read_text())["cloud_stats"]["counts"]
    dots = [a for t, a in page.marks if t == "circle" and a.get("fill") == RELIABLE_COLOR]
    crosses = [a for t, a in page.marks if t == "path" and a.get("stroke") == FALLBACK_COLOR]
    assert len(dots) == counts["reliable_pairs"]
    assert len(dots) + len(crosses) == counts["pairs"] == counts["frames"]
    assert "Calibration" in "".join(page.text) and "None: the ideal head" in "".join(page.text)


def test_summary_times_the_report_and_no_report_skips_it(small_scan, run_out, tmp_path):
    timings = json.loads((run_out / "summary.json").read_text())["timings"]
    assert 0 < timings["report_s"] < timings["total_s"]
    out = tmp_path / "quiet"
    assert main(["-q", "run", str(small_scan.root), "-o", str(out), "--no-report"]) == 0
    assert (out / "planes.json").is_file() and not (out / REPORT_NAME).exists()
    assert "report_s" not in json.loads((out / "summary.json").read_text())["timings"]


def test_planes_report_of_a_cloud_file_escapes_its_name(run_out, tmp_path):
    cloud = tmp_path / "<img src=x onerror=window.pwned=3>.ply"
    shutil.copy(run_out / "cloud.ply", cloud)
    out = tmp_path / "planes"
    assert main(["-q", "planes", str(cloud), "-o", str(out)]) == 0
    text = (out / REPORT_NAME).read_text("utf-8")
    assert "<img src=x" not in text and "&lt;img src=x onerror=window.pwned=3&gt;.ply" in text
    page = _Page(text)
    assert len([r for r in page.rows if r.get("class") == "plane-row"]) == \
        len(json.loads((out / "planes.json").read_text())["planes"])
    assert "no rangefinder figures" in "".join(page.text)
    # summary.json times every stage: read, frame search (its steps), levels, elements, each
    # write, the report; the stages lie within the whole run
    summary = json.loads((out / "summary.json").read_text())
    t = summary["timings_s"]
    stages = ("read_s", "frame_s", "levels_s", "images_s", "elements_s", "polygons_s", "write_s", "report_s")
    assert all(t[k] >= 0 for k in stages) and sum(t[k] for k in stages) <= t["run_s"]
    assert set(summary["writes_s"]) == {"planes.json", "planes.ply", "planes.glb", "levels", "preview.png"}
    # preview.png is drawn on a thread beside the other writes and the report: those on the main
    # thread lie within write_s (which adds any wait for the preview), the preview within the run
    assert sum(v for k, v in summary["writes_s"].items() if k != "preview.png") <= t["write_s"]
    assert summary["writes_s"]["preview.png"] <= t["run_s"] - t["read_s"] - t["frame_s"]
    assert {"normals_s", "modes_s", "refine_s"} <= set(summary["frame_steps_s"])
    assert summary["frame_steps_s"]["total_s"] <= t["frame_s"]
    assert main(["-q", "planes", str(cloud), "-o", str(tmp_path / "p2"), "--no-report"]) == 0
    assert not (tmp_path / "p2" / REPORT_NAME).exists()


def test_view_keeps_to_the_point_budget_and_the_page_stays_small():
    rng = np.random.default_rng(3)
    n = 1_000_000
    cloud = type("Cloud", (), {})()
    cloud.points = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
    i = np.arange(n)
    cloud.colors = np.stack([i >> 16, (i >> 8) & 255, i & 255], 1).astype(np.uint8)  # the index
    view = view_data(cloud, None)
    pts, cols = _decoded_cloud(view)
    assert view["cloud"]["count"] == len(pts) == POINT_BUDGET and view["points_total"] == n
    picked = (cols[:, 0].astype(np.int64) << 16) | (cols[:, 1].astype(np.int64) << 8) | cols[:, 2]
    assert len(np.unique(picked)) == POINT_BUDGET  # distinct points of the cloud ...
    step = np.array(view["cloud"]["scale"]) / 65535.0
    assert np.all(np.abs(pts - cloud.points[picked]) <= step / 2 + 1e-6)  # ... where they are
    assert abs(np.mean(picked < n // 2) - 0.5) < 0.01  # an even subsample of the whole cloud
    text = report_html({"points": n}, cloud=cloud, planes=None)
    assert len(text.encode("utf-8")) < 15e6


def test_calibration_in_the_summary_is_shown_escaped():
    summary = {"frames": 4, "calibration": {"file": "<cal>.toml", "sha256": "ab" * 32}}
    text = report_html(summary)
    assert "&lt;cal&gt;.toml" in text and "<cal>" not in text and "ab" * 32 in text


# ----------------------------------------------------------------------------------------------
# The batch's index, as a file


def test_batch_index_lists_every_scan_set_and_links_the_finished_ones(batch_root):
    camp, root = batch_root
    text = (root / REPORT_NAME).read_text("utf-8")
    assert "<script>window.pwned" not in text  # both names and the error message escaped
    page = _Page(text)
    rows = {r["data-status"] for r in page.rows if r.get("class") == "scanset-row"}
    assert rows == {"ok", "failed"}
    summary = json.loads((root / "batch.json").read_text())
    failed = next(r for r in summary["scansets"] if r["status"] == "failed")
    assert failed["error"] and " ".join(failed["error"].split()) in " ".join("".join(page.text).split())
    assert len(page.links) == 1
    assert (root / unquote(page.links[0])).resolve() == (root / EVIL / REPORT_NAME).resolve()
    # a rerun skips the finished scan set; its link stays
    assert main(["-q", "batch", str(camp), "-o", str(root)]) == 1
    again = _Page((root / REPORT_NAME).read_text("utf-8"))
    assert {r["data-status"] for r in again.rows if r.get("class") == "scanset-row"} == {"skipped", "failed"}
    assert [(root / unquote(h)).is_file() for h in again.links] == [True]


def test_batch_without_reports(small_scan, tmp_path):
    shutil.copytree(small_scan.root, tmp_path / "camp" / "a")
    root = tmp_path / "root"
    assert main(["-q", "batch", str(tmp_path / "camp"), "-o", str(root), "--no-report"]) == 0
    assert (root / "batch.json").is_file() and not (root / REPORT_NAME).exists()
    assert (root / "a" / "planes.json").is_file() and not (root / "a" / REPORT_NAME).exists()


# ----------------------------------------------------------------------------------------------
# In a real browser


def _chromium() -> str:
    exe = find_chromium()
    if exe is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium; .ci/run installs it), "
                    "so report.html cannot be checked in a browser here")
    return exe


def test_report_renders_in_chromium(run_out):
    exe = _chromium()
    planes = json.loads((run_out / "planes.json").read_text())["planes"]
    view = json.loads(_Page((run_out / REPORT_NAME).read_text("utf-8")).scripts["report-data"])
    # hover and click the middle of each plane's largest triangle; the first plane not hidden
    # behind another answers (the tooltip names it, the click marks its table row)
    targets = []
    for p in view["planes"]:
        v = np.frombuffer(base64.b64decode(p["vertices_f32"]), "<f4").reshape(-1, 3).astype(np.float64)
        t = np.frombuffer(base64.b64decode(p["triangles_u32"]), "<u4").reshape(-1, 3)
        areas = np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
        targets.append(v[t[int(np.argmax(areas))]].mean(0).tolist())
    probe = f"""(() => {{
      const c = document.querySelector('#viewer canvas'), out = [];
      for (const xyz of {json.dumps(targets)}) {{
        const [x, y] = window.lvlgpuReport.screenOf(xyz);
        c.dispatchEvent(new PointerEvent('pointermove', {{clientX: x, clientY: y, bubbles: true}}));
        const tip = document.getElementById('tip');
        c.dispatchEvent(new MouseEvent('click', {{clientX: x, clientY: y, bubbles: true}}));
        const row = document.querySelector('tr.plane-row.picked');
        out.push([tip.hidden ? null : tip.textContent, row ? Number(row.dataset.plane) : null]);
      }}
      return out; }})()"""
    res = load_page(run_out / REPORT_NAME, ready=READY, chromium=exe, expressions={
        "state": "({ready: lvlgpuReport.ready, error: lvlgpuReport.error, points: lvlgpuReport.points})",
        "rows": "document.querySelectorAll('#planes-table tbody tr.plane-row').length",
        "canvas": "(() => { const r = document.querySelector('#viewer canvas').getBoundingClientRect();"
                  " return [r.left, r.top, r.width, r.height]; })()",
        "webgl2": "!!document.querySelector('#viewer canvas').getContext('webgl2')",
    })
    assert res.errors == [], res.errors
    assert res.ready and res.values["state"]["ready"] and res.values["state"]["error"] is None
    assert res.values["webgl2"]
    assert res.values["state"]["points"] == len(read_cloud(run_out / "cloud.ply").points)
    assert res.values["rows"] == len(planes)
    # the screenshot's canvas: not blank, and many colours (the cloud's, the planes' over it)
    img = cv2.imdecode(np.frombuffer(res.screenshot_png, np.uint8), cv2.IMREAD_COLOR)
    x, y, w, h = (int(round(v)) for v in res.values["canvas"])
    canvas = img[y + 2:y + h - 2, x + 2:x + w - 2].reshape(-1, 3)
    background = np.all(canvas == canvas[0], axis=1).mean()
    colours = len(np.unique(canvas, axis=0))
    assert background < 0.97 and colours > 200, (background, colours)
    # hovering and clicking a plane polygon show its figures
    picks = load_page(run_out / REPORT_NAME, ready=READY, chromium=exe, screenshot=False,
                      expressions={"picks": probe}).values["picks"]
    hits = [(tip, row) for tip, row in picks if tip is not None]
    assert hits, picks
    by_id = {p["id"]: p for p in planes}
    for tip, row in hits:
        p = by_id[row]
        assert tip.startswith(f"plane {row}: {p['area_m2']:.2f} m²") and f"{p['holes']} hole" in tip


def test_batch_index_in_chromium_links_resolve_and_nothing_runs_from_names(batch_root):
    exe = _chromium()
    _, root = batch_root
    res = load_page(root / REPORT_NAME, chromium=exe, screenshot=False, expressions={
        "links": "[...document.querySelectorAll('a.report-link')].map(a => a.href)",
        "pwned": "typeof window.pwned",
        "text": "document.body.innerText",
    })
    assert res.errors == [], res.errors
    assert res.values["pwned"] == "undefined"
    assert EVIL in res.values["text"] and BROKEN in res.values["text"]
    assert res.values["links"]
    for href in res.values["links"]:
        url = urlparse(href)
        assert url.scheme == "file" and Path(unquote(url.path)).is_file(), href
    # the linked report opens too, without errors, its title the escaped name shown as text
    linked = load_page(Path(unquote(urlparse(res.values["links"][0]).path)), ready=READY, chromium=exe,
                       screenshot=False, expressions={"h1": "document.querySelector('h1').textContent",
                                                      "pwned": "typeof window.pwned"})
    assert linked.errors == [] and linked.ready
    assert linked.values == {"h1": EVIL, "pwned": "undefined"}
