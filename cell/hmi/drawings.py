"""SVG drawings of the HMI: the PackML state diagram (from ``cell.core.packml``'s table), the pallet map, bar
charts and a histogram. Plain SVG text, every label escaped; no script, no external resource."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from html import escape

from cell.core.packml import ACTING_STATES, TRANSITIONS, State

#: Where each state sits in the diagram (column, row), after the usual PackML picture: the production
#: loop on top, hold and suspend below Execute, the stop and abort paths at the bottom.
LAYOUT: Mapping[State, tuple[int, int]] = {
    State.RESETTING: (0, 1),
    State.IDLE: (0, 0),
    State.STARTING: (1, 0),
    State.EXECUTE: (2, 0),
    State.COMPLETING: (3, 0),
    State.COMPLETE: (4, 0),
    State.HOLDING: (1, 1),
    State.HELD: (1, 2),
    State.UNHOLDING: (2, 1),
    State.SUSPENDING: (3, 1),
    State.SUSPENDED: (3, 2),
    State.UNSUSPENDING: (4, 1),
    State.STOPPED: (0, 2),
    State.STOPPING: (0, 3),
    State.CLEARING: (2, 3),
    State.ABORTED: (3, 3),
    State.ABORTING: (4, 3),
}
_W, _H, _DX, _DY, _PAD = 118, 34, 150, 70, 12


def _centre(s: State) -> tuple[float, float]:
    c, r = LAYOUT[s]
    return _PAD + c * _DX + _W / 2, _PAD + r * _DY + _H / 2


def _edge_point(a: State, b: State) -> tuple[float, float, float, float]:
    """From the border of ``a``'s box towards ``b``'s."""
    (x1, y1), (x2, y2) = _centre(a), _centre(b)
    dx, dy = x2 - x1, y2 - y1

    # clip the segment to the two boxes
    def clip(dx: float, dy: float) -> float:
        tx = (_W / 2) / abs(dx) if dx else float("inf")
        ty = (_H / 2) / abs(dy) if dy else float("inf")
        return min(tx, ty)

    t = clip(dx, dy)
    return x1 + dx * t, y1 + dy * t, x2 - dx * t, y2 - dy * t


def state_diagram(current: State) -> str:
    """The PackML states and the transitions of the table (Stop and Abort, accepted almost everywhere, are
    written as a note rather than drawn from every box); ``current`` is lit."""
    edges: dict[tuple[State, State], list[str]] = {}
    for row in TRANSITIONS:
        if row.trigger_name in ("Stop", "Abort", "abort") or row.source == row.dest:
            continue
        edges.setdefault((row.source, row.dest), []).append(row.trigger_name)
    width = _PAD * 2 + 4 * _DX + _W
    height = _PAD * 2 + 3 * _DY + _H + 26
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" class="packml" role="img" '
        f'aria-label="PackML state diagram, current state {escape(current.label)}">',
        '<defs><marker id="arr" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="7" markerHeight="7" '
        'orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" class="arrowhead"/></marker></defs>',
    ]
    for (a, b), names in sorted(edges.items()):
        x1, y1, x2, y2 = _edge_point(a, b)
        # a command and the event of the same name (Hold / hold) are one arrow, one label
        label = "/".join({n.lower(): n for n in reversed(names) if n != "SC"}.values())
        out.append(
            f'<line x1="{x1:.0f}" y1="{y1:.0f}" x2="{x2:.0f}" y2="{y2:.0f}" class="edge" marker-end="url(#arr)"/>'
        )
        if label:
            out.append(
                f'<text x="{(x1 + x2) / 2:.0f}" y="{(y1 + y2) / 2 - 3:.0f}" class="edge-label">{escape(label)}</text>'
            )
    for s, (c, r) in LAYOUT.items():
        x, y = _PAD + c * _DX, _PAD + r * _DY
        cls = "state" + (" acting" if s in ACTING_STATES else " wait") + (" lit" if s == current else "")
        out.append(
            f'<g class="{cls}" id="st-{s.label}"><rect x="{x}" y="{y}" width="{_W}" height="{_H}" rx="{12 if s in ACTING_STATES else 3}"/>'
            f'<text x="{x + _W / 2}" y="{y + _H / 2 + 5}">{s.value} {escape(s.label)}</text></g>'
        )
    out.append(
        f'<text x="{_PAD}" y="{height - 8}" class="note">Stop: from every state but Stopped, Stopping, the abort '
        "path and Clearing. Abort: from every state but Aborting and Aborted.</text>"
    )
    out.append("</svg>")
    return "".join(out)


def pallet_map(rows: int, cols: int, occupied: Mapping, uncertain: Mapping, *, pallet_id: int) -> str:
    """One circle per slot: filled = a part (its id on hover and below), dashed = unconfirmed, empty = free."""
    cell, pad = 58, 10
    w, h = pad * 2 + cols * cell, pad * 2 + rows * cell
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" class="pallet" role="img" '
        f'aria-label="pallet {pallet_id}: {len(occupied)} of {rows * cols} slots occupied">'
    ]
    for r in range(rows):
        for c in range(cols):
            cx, cy = pad + c * cell + cell / 2, pad + r * cell + cell / 2
            slot = (r, c)
            if slot in occupied:
                pid = str(occupied[slot])
                cls, title, short = "slot occupied", f"slot {r},{c}: {pid} (good)", pid.rsplit("-", 1)[-1]
            elif slot in uncertain:
                pid = str(uncertain[slot])
                cls, title, short = "slot uncertain", f"slot {r},{c}: {pid} unconfirmed", "?"
            else:
                cls, title, short = "slot free", f"slot {r},{c}: free", ""
            out.append(
                f'<g class="{cls}" data-slot="{r},{c}"><title>{escape(title)}</title>'
                f'<circle cx="{cx}" cy="{cy}" r="{cell / 2 - 5}"/>'
                f'<text x="{cx}" y="{cy + 4}">{escape(short)}</text></g>'
            )
    out.append("</svg>")
    return "".join(out)


def bar_chart(items: Sequence[tuple[str, float]], *, unit: str = "", title: str) -> str:
    """Horizontal bars, one per (label, value)."""
    if not items:
        return f'<p class="empty">{escape(title)}: nothing yet</p>'
    row, label_w, bar_w, pad = 22, 150, 300, 6
    top = max(v for _, v in items) or 1.0
    h = pad * 2 + row * len(items)
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {label_w + bar_w + 90} {h}" class="chart" '
        f'role="img" aria-label="{escape(title)}">'
    ]
    for i, (label, v) in enumerate(items):
        y = pad + i * row
        w = bar_w * v / top
        shown = f"{v:.0f}" if float(v).is_integer() else f"{v:.1f}"
        out.append(
            f'<text x="{label_w - 6}" y="{y + 15}" class="bar-label">{escape(str(label))}</text>'
            f'<rect x="{label_w}" y="{y + 3}" width="{w:.1f}" height="{row - 6}" class="bar"/>'
            f'<text x="{label_w + w + 4:.1f}" y="{y + 15}" class="bar-value">{shown}{escape(unit)}</text>'
        )
    out.append("</svg>")
    return "".join(out)


def histogram(values: Sequence[float], *, bins: int = 12, unit: str = "s", title: str) -> str:
    if not values:
        return f'<p class="empty">{escape(title)}: nothing yet</p>'
    lo, hi = min(values), max(values)
    span = (hi - lo) or 1.0
    counts = [0] * bins
    for v in values:
        counts[min(bins - 1, int((v - lo) / span * bins))] += 1
    bw, h, pad, base = 34, 140, 8, 22
    top = max(counts)
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {pad * 2 + bins * bw} {h + base}" class="chart" '
        f'role="img" aria-label="{escape(title)}">'
    ]
    for i, n in enumerate(counts):
        bh = (h - 16) * n / top
        x = pad + i * bw
        out.append(
            f'<rect x="{x + 2}" y="{h - bh:.1f}" width="{bw - 4}" height="{bh:.1f}" class="bar"><title>'
            f"{lo + i * span / bins:.2f}-{lo + (i + 1) * span / bins:.2f} {escape(unit)}: {n}</title></rect>"
        )
        if n:
            out.append(f'<text x="{x + bw / 2}" y="{h - bh - 3:.1f}" class="bar-value mid">{n}</text>')
    out.append(
        f'<text x="{pad}" y="{h + 16}" class="axis">{lo:.2f} {escape(unit)}</text>'
        f'<text x="{pad + bins * bw}" y="{h + 16}" class="axis end">{hi:.2f} {escape(unit)}</text></svg>'
    )
    return "".join(out)
