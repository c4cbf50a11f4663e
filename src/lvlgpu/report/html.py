"""HTML building blocks of the report pages: escaping, the page frame, tables, embedded assets.

Every text that comes from inputs (file names, paths, error messages, settings) passes through
:func:`esc` (element text and attribute values) or :func:`script_json` (data read by the page's
script), so a name like ``<script>`` is shown as text and never parsed as markup.
"""

from __future__ import annotations

import base64
import html
import json
import math
from functools import lru_cache
from importlib import resources

#: the vendored three.js files (see vendor/README.md): import-map name -> file
THREE_MODULES = {"three-core": "three.core.min.js", "three": "three.module.min.js",
                 "three/addons/controls/OrbitControls.js": "OrbitControls.js"}


def esc(value) -> str:
    """``value`` as HTML text, safe in element content and in quoted attribute values."""
    return html.escape(str(value), quote=True)


def script_json(value) -> str:
    """JSON for a ``<script type="application/json">`` element.

    ``<``, ``>`` and ``&`` are written as JSON escapes, so no ``</script>`` or ``<!--`` inside a
    string can end or change the element; the parsed value is unchanged.
    """
    text = json.dumps(value, separators=(",", ":"), allow_nan=False, default=_plain)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _plain(value):
    """JSON for numpy scalars and arrays (and anything else as its text)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def fmt_num(value, digits: int = 3) -> str:
    """A number for a table cell: ``digits`` decimals, thousands apart for whole numbers; '-' for None."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return f"{value:,}".replace(",", "\u2009")
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.{digits}f}"
    return esc(value)


def asset_text(name: str) -> str:
    """A file of lvlgpu/report/assets (package data)."""
    return resources.files("lvlgpu.report").joinpath("assets", name).read_text("utf-8")


@lru_cache(maxsize=1)
def import_map() -> str:
    """The ``<script type="importmap">`` that serves the vendored three.js from data: URLs.

    A file:// page may not import another file (Chrome treats it as a cross-origin fetch), so the
    modules travel inside the page. three.module.min.js imports ``./three.core.min.js``, which a
    data: URL cannot resolve; it is renamed to the bare name ``three-core``, mapped here.
    """
    vendor = resources.files("lvlgpu.report").joinpath("vendor")
    imports = {}
    for name, file in THREE_MODULES.items():
        code = vendor.joinpath(file).read_text("utf-8")
        if file == "three.module.min.js":
            code = code.replace('"./three.core.min.js"', '"three-core"')
        imports[name] = "data:text/javascript;base64," + b64(code.encode("utf-8"))
    return f'<script type="importmap">{script_json({"imports": imports})}</script>'


def page(title: str, body: str, *, head: str = "") -> str:
    """A whole HTML document: ``title`` (plain text, escaped here), ``body`` and ``head`` (markup)."""
    return ("<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{esc(title)}</title><style>{asset_text('report.css')}</style>{head}</head>\n"
            f"<body>\n{body}\n</body></html>\n")


def table(header: list[str], rows: list[list[str]], *, numeric: set[int] = frozenset(),
          attrs: str = "", row_attrs: list[str] | None = None) -> str:
    """A table; ``header`` and ``rows`` are markup (escape text first), ``numeric`` right-aligns columns."""
    def cls(i):
        return ' class="num"' if i in numeric else ""

    head = "".join(f"<th{cls(i)}>{h}</th>" for i, h in enumerate(header))
    body = []
    for r, row in enumerate(rows):
        extra = f" {row_attrs[r]}" if row_attrs else ""
        body.append(f"<tr{extra}>" + "".join(f"<td{cls(i)}>{c}</td>" for i, c in enumerate(row)) + "</tr>")
    return f"<table {attrs}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def flatten(value, prefix: str = "") -> list[tuple[str, object]]:
    """Nested dicts as (dotted key, leaf value) pairs, in order; lists of scalars stay one value."""
    if isinstance(value, dict):
        out = []
        for k, v in value.items():
            out.extend(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return [(prefix, value)]


def key_values(pairs: list[tuple[str, object]]) -> str:
    """A definition list of (key, value) pairs, both escaped."""
    items = "".join(f"<dt>{esc(k)}</dt><dd class=\"mono\">{esc(_text(v))}</dd>" for k, v in pairs)
    return f'<dl class="kv">{items}</dl>'


def _text(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_text(v) for v in value) + "]"
    return str(value)
