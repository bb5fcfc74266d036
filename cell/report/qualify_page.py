"""The HTML page of a recipe qualification: the table of :class:`cell.qualify.Qualification` with each
image's overlay embedded (base64 PNG), so the page is one self-contained file to archive with the recipe."""

from __future__ import annotations

import base64
import html

import cv2
import numpy as np

from cell.qualify import FEEDER_COLUMNS, ImageResult, Qualification
from vision.overlay import draw_identification
from vision.overlay_inspection import draw_inspection

#: Overlays are scaled to this width: a page of full-resolution close-ups would be tens of MB.
OVERLAY_WIDTH_PX = 480

STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.1em; margin-top: 1.5em; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
th, td { border: 1px solid #bbb; padding: 3px 8px; text-align: right; font-size: 0.9em; }
th { background: #eee; } td.name { text-align: left; font-family: monospace; }
td.bad, span.bad { color: #b00; font-weight: bold; } td.good, span.good { color: #070; font-weight: bold; }
.summary { font-size: 1.1em; margin: 0.5em 0; }
figure { display: inline-block; margin: 0 1em 1em 0; vertical-align: top; }
figcaption { font-family: monospace; font-size: 0.85em; }
"""


def _png_data_uri(bgr: np.ndarray) -> str:
    h, w = bgr.shape[:2]
    if w > OVERLAY_WIDTH_PX:
        bgr = cv2.resize(
            bgr, (OVERLAY_WIDTH_PX, round(h * OVERLAY_WIDTH_PX / w)), interpolation=cv2.INTER_AREA
        )
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:  # pragma: no cover - encoding a uint8 BGR array does not fail
        raise RuntimeError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def overlay(r: ImageResult) -> np.ndarray | None:
    """The image with what the vision found drawn on it, or None when the image could not be measured."""
    if r.pixels is None:
        return None
    if r.identification is not None:
        return draw_identification(r.pixels, r.identification, r.orientations or None)
    if r.inspection is not None:
        return draw_inspection(r.pixels, r.inspection)
    return None


def _td(r: ImageResult, name: str) -> str:
    c = next((c for c in r.checks if c.name == name), None)
    if c is None:
        return "<td>-</td>"
    text = html.escape(str(c.measured)) + ("" if c.expected is None else f" / {html.escape(str(c.expected))}")
    cls = "" if c.expected is None else (' class="good"' if c.ok else ' class="bad"')
    return f"<td{cls}>{text}</td>"


def _result_td(r: ImageResult) -> str:
    if r.passed:
        return '<td class="good">pass</td>'
    return f'<td class="bad">FAIL: {html.escape("; ".join(r.failures))}</td>'


def render_html(q: Qualification) -> str:
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>Recipe qualification: {html.escape(q.recipe_name)}</title><style>{STYLE}</style></head><body>",
        f"<h1>Recipe qualification: {html.escape(q.recipe_name)}</h1>",
        f"<p>vision digest <code>{q.vision_digest[:16]}</code>, orientation model <code>{html.escape(q.model or '-')}</code>. "
        "Cells read <i>measured / label</i>.</p>",
    ]
    n_fail = len(q.failed)
    verdict = (
        '<span class="good">PASS</span>'
        if q.passed
        else f'<span class="bad">FAIL ({n_fail} image{"s" * (n_fail != 1)})</span>'
    )
    parts.append(
        f"<p class='summary'>{len(q.results) - n_fail} of {len(q.results)} images pass: {verdict}</p>"
    )
    feeder = [r for r in q.results if r.kind == "feeder"]
    if feeder:
        parts.append("<h2>Feeder images</h2><table><tr><th>image</th><th>px/mm</th>")
        parts.append("".join(f"<th>{c}</th>" for c in (*FEEDER_COLUMNS, "unknown")) + "<th>result</th></tr>")
        for r in feeder:
            cells = "".join(_td(r, c) for c in (*FEEDER_COLUMNS, "unknown"))
            parts.append(
                f"<tr><td class='name'>{html.escape(r.image)}</td><td>{r.px_per_mm or '-'}</td>{cells}{_result_td(r)}</tr>"
            )
        parts.append("</table>")
    closeups = [r for r in q.results if r.kind == "closeup"]
    if closeups:
        names = sorted(
            {m.name for r in closeups for m in r.margins}, key=["pitch", "lean", "width", "length"].index
        )
        parts.append(
            "<h2>Close-ups</h2><table><tr><th>image</th><th>px/mm</th><th>teeth</th><th>notches</th><th>verdict</th>"
        )
        parts.append("".join(f"<th>{n} margin</th>" for n in names) + "<th>result</th></tr>")
        for r in closeups:
            ms = {m.name: m for m in r.margins}
            mcells = "".join(
                f"<td class='{'good' if ms[n].margin >= 0 else 'bad'}'>{ms[n].margin:+.3f} {ms[n].unit} "
                f"(tol {ms[n].tolerance:g})</td>"
                if n in ms
                else "<td>-</td>"
                for n in names
            )
            cells = "".join(_td(r, c) for c in ("teeth", "notches", "verdict"))
            parts.append(
                f"<tr><td class='name'>{html.escape(r.image)}</td><td>{r.px_per_mm or '-'}</td>{cells}{mcells}{_result_td(r)}</tr>"
            )
        parts.append("</table>")
    parts.append("<h2>Overlays</h2>")
    for r in q.results:
        pic = overlay(r)
        if pic is None:
            continue
        mark = "pass" if r.passed else "FAIL"
        parts.append(
            f"<figure><img src='{_png_data_uri(pic)}' alt='{html.escape(r.image)}'>"
            f"<figcaption>{html.escape(r.image)}: {mark}</figcaption></figure>"
        )
    parts.append("</body></html>")
    return "\n".join(parts)
