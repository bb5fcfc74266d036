"""The HTML report: one self-contained file (charts embedded as SVG, no script, no network) for people to read.

Charts (matplotlib, Agg backend): yield per lot, defect Pareto with its cumulative share, part cycle-time
histogram, step-time box plots, PackML state timeline per lot, and the OEE components per group, where a
performance above 100 % is drawn hatched and flagged as a wrong ideal cycle time.
"""

from __future__ import annotations

import html
import io
import time
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display: the report is written to a file
import matplotlib.pyplot as plt  # noqa: E402

from cell.report.production import (  # noqa: E402
    GROUP_COLUMNS,
    Detail,
    GroupRow,
    Selection,
    detail_cycle_times_s,
    group_cells,
    summarize,
)

#: PackML state colours of the timeline (others grey): producing green, held/suspended amber, faults red.
STATE_COLOURS = {
    "Execute": "#2e7d32",
    "Starting": "#81c784",
    "Completing": "#81c784",
    "Resetting": "#90caf9",
    "Idle": "#bbdefb",
    "Holding": "#ffb74d",
    "Held": "#f57c00",
    "Unholding": "#ffb74d",
    "Suspending": "#ffe082",
    "Suspended": "#ffca28",
    "Unsuspending": "#ffe082",
    "Stopping": "#b0bec5",
    "Stopped": "#78909c",
    "Aborting": "#e57373",
    "Aborted": "#c62828",
    "Clearing": "#ef9a9a",
    "Complete": "#1b5e20",
}
#: The timeline shows at most this many lots (the latest); the rest are in the tables.
TIMELINE_LOTS = 12


def _svg(fig) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    plt.close(fig)
    text = buf.getvalue()
    return text[text.index("<svg") :]


def _empty(title: str) -> str:
    return f"<p class='empty'>{html.escape(title)}: no data in this selection</p>"


def chart_yield(lot_rows: Sequence[GroupRow]) -> str:
    rows = [g for g in lot_rows if g.parts]
    if not rows:
        return _empty("Yield per lot")
    fig, ax = plt.subplots(figsize=(8, 3.2))
    labels = [
        g.key
        if len(g.cells) != 1 or len({c for r in rows for c in r.cells}) == 1
        else f"{g.cells[0]}/{g.key}"
        for g in rows
    ]
    ax.bar(range(len(rows)), [100 * (g.yield_frac or 0) for g in rows], color="#2e7d32")
    ax.set_xticks(
        range(len(rows)),
        labels,
        rotation=45 if len(rows) > 6 else 0,
        ha="right" if len(rows) > 6 else "center",
        fontsize=8,
    )
    ax.set_ylim(0, 100)
    ax.set_ylabel("yield %")
    ax.set_title("Yield per lot (good / parts)")
    for i, g in enumerate(rows):
        ax.annotate(
            f"{g.good}/{g.parts}", (i, 100 * (g.yield_frac or 0)), ha="center", va="bottom", fontsize=7
        )
    return _svg(fig)


def chart_pareto(pareto: Sequence[tuple[str, int]]) -> str:
    if not pareto:
        return _empty("Defect Pareto")
    fig, ax = plt.subplots(figsize=(8, 3.2))
    kinds, counts = zip(*pareto, strict=True)
    ax.bar(kinds, counts, color="#c62828")
    ax.set_ylabel("parts")
    total = sum(counts)
    cum, run = [], 0
    for c in counts:
        run += c
        cum.append(100 * run / total)
    ax2 = ax.twinx()
    ax2.plot(kinds, cum, color="#37474f", marker="o")
    ax2.set_ylim(0, 105)
    ax2.set_ylabel("cumulative %")
    ax.set_title("Defect Pareto")
    ax.tick_params(axis="x", labelsize=8)
    return _svg(fig)


def chart_cycle_histogram(cycles_s: Sequence[float]) -> str:
    if not cycles_s:
        return _empty("Part cycle time")
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.hist(cycles_s, bins=min(40, max(5, len(cycles_s) // 3)), color="#1565c0")
    ax.set_xlabel("part cycle time s (first step start to last step end)")
    ax.set_ylabel("parts")
    ax.set_title("Part cycle-time histogram")
    return _svg(fig)


def chart_step_boxes(by_step: dict[str, list[float]]) -> str:
    if not by_step:
        return _empty("Step times")
    fig, ax = plt.subplots(figsize=(8, 3.2))
    names = list(by_step)
    ax.boxplot([by_step[n] for n in names], tick_labels=names, showfliers=True)
    ax.set_ylabel("duration s")
    ax.set_title("Step times")
    return _svg(fig)


def chart_timeline(states: Sequence[dict]) -> str:
    lots: dict[tuple[str, str], list] = defaultdict(list)
    for s in states:
        if s["lot_id"] is not None:
            lots[(s["cell_id"], s["lot_id"])].append(s)
    if not lots:
        return _empty("PackML state timeline")
    keys = sorted(lots, key=lambda k: min(s["t_enter"] for s in lots[k]))[-TIMELINE_LOTS:]
    fig, ax = plt.subplots(figsize=(8, 0.5 + 0.45 * len(keys)))
    seen = set()
    for i, key in enumerate(keys):
        t0 = min(s["t_enter"] for s in lots[key])
        for s in lots[key]:
            name = s["state_name"]
            ax.broken_barh(
                [(s["t_enter"] - t0, max(s["duration_s"], 1e-3))], (i - 0.4, 0.8),
                color=STATE_COLOURS.get(name, "#9e9e9e"), label=None if name in seen else name,
            )  # fmt: skip
            seen.add(name)
    cells = {k[0] for k in keys}
    ax.set_yticks(range(len(keys)), [k[1] if len(cells) == 1 else f"{k[0]}/{k[1]}" for k in keys], fontsize=8)
    ax.set_xlabel("s since the lot's first state")
    ax.set_title("PackML state timeline")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=7, frameon=False)
    return _svg(fig)


def chart_oee(groups: Sequence[GroupRow], group_by: str) -> str:
    rows = [g for g in groups if g.parts][-20:]
    if not rows:
        return _empty("OEE components")
    fig, ax = plt.subplots(figsize=(8, 3.4))
    comps = (
        ("availability", "#1565c0"),
        ("performance", "#6a1b9a"),
        ("quality", "#2e7d32"),
        ("oee", "#37474f"),
    )
    width = 0.2
    top = 100.0
    for j, (name, colour) in enumerate(comps):
        for i, g in enumerate(rows):
            v = getattr(g.oee, name)
            if v is None:
                continue
            flagged = name == "performance" and bool(g.oee.warnings)
            top = max(top, 100 * v)
            ax.bar(
                i + (j - 1.5) * width, 100 * v, width, color="white" if flagged else colour, edgecolor=colour,
                hatch="//" if flagged else None, label=name if i == 0 else None,
            )  # fmt: skip
            if flagged:
                ax.annotate(
                    "wrong ideal\ncycle time",
                    (i + (j - 1.5) * width, 100 * v),
                    ha="center",
                    va="bottom",
                    fontsize=7,
                    color="#b71c1c",
                )
    ax.axhline(100, color="#b71c1c", linewidth=0.8, linestyle="--")
    ax.set_ylim(0, min(top * 1.15, 1000))
    ax.set_xticks(range(len(rows)), [g.key for g in rows], fontsize=8, rotation=30 if len(rows) > 5 else 0)
    ax.set_ylabel("%")
    ax.set_title(f"OEE components per {group_by}")
    ax.legend(fontsize=7, ncols=4, loc="upper right")
    return _svg(fig)


_CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#212121;max-width:1100px}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:28px 0 8px;border-bottom:1px solid #ddd}
.meta{color:#616161;font-size:13px}table{border-collapse:collapse;font-size:13px}
td,th{padding:3px 8px;border-bottom:1px solid #eee;text-align:right}td:first-child,th:first-child{text-align:left}
.warn{background:#ffebee;color:#b71c1c;padding:8px 12px;border-left:4px solid #c62828;margin:8px 0}
.grid{display:grid;grid-template-columns:1fr;gap:8px}.empty{color:#9e9e9e}svg{max-width:100%;height:auto}
.kpi{display:inline-block;margin:0 18px 8px 0}.kpi b{font-size:20px;display:block}
"""


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def render_html(
    detail: Detail,
    groups: Sequence[GroupRow],
    lot_rows: Sequence[GroupRow],
    group_by: str,
    selection: Selection,
    source: str,
    *,
    ideal_cycle_s: float | None = None,
) -> str:
    r = summarize(detail, ideal_cycle_s=ideal_cycle_s)
    by_step: dict[str, list[float]] = defaultdict(list)
    for s in detail.steps:
        by_step[s["step"]].append(s["t_end"] - s["t_start"])
    warnings = [f"{group_by} {g.key}: {w}" for g in groups for w in g.oee.warnings]
    warnings += [f"selection: {w}" for w in r.oee.warnings if not warnings]
    kpis = (
        ("parts", str(r.parts)), ("good", str(r.good)), ("reject", str(r.reject)), ("lost", str(r.lost)),
        ("yield", _pct(r.yield_frac)), ("OEE", _pct(r.oee.oee)), ("alarms", str(r.alarms)),
    )  # fmt: skip
    alarm_rows = Counter((a["code"], a["category"]) for a in detail.alarms).most_common(15)
    created = time.strftime("%Y-%m-%d %H:%M", time.localtime())
    sections = [
        f"<h1>Production report</h1><p class='meta'>{html.escape(selection.describe())} · cells "
        f"{html.escape(', '.join(r.cells) or '-')} · lots {len(r.lot_ids)} · source {html.escape(source)} · "
        f"made {created}</p>",
        "".join(f"<span class='kpi'><b>{html.escape(v)}</b>{html.escape(k)}</span>" for k, v in kpis),
        "".join(f"<div class='warn'>{html.escape(w)}</div>" for w in warnings),
        f"<h2>Per {html.escape(group_by)}</h2>",
        _table([group_by, *GROUP_COLUMNS], [[g.key, *group_cells(g)] for g in groups]),
        "<h2>Yield</h2>", chart_yield(lot_rows),
        "<h2>OEE components</h2>", chart_oee(groups, group_by),
        "<h2>Defects</h2>", chart_pareto(r.defect_pareto),
        "<h2>Cycle times</h2><div class='grid'>",
        chart_cycle_histogram([c for c, _ in detail_cycle_times_s(detail).values()]), chart_step_boxes(dict(sorted(by_step.items()))),
        "</div>",
        _table(
            ["step", "n", "median s", "p95 s", "ok"],
            [[k, st.n, f"{st.median_s:.3f}", f"{st.p95_s:.3f}", _pct(st.ok_frac)] for k, st in r.step_times.items()],
        ),
        "<h2>PackML states</h2>", chart_timeline(detail.states),
        _table(["state", "time s"], [[k, f"{v:.1f}"] for k, v in r.state_times_s.items()]),
        "<h2>Alarms</h2>",
        _table(["code", "category", "count"], [[c, cat, n] for (c, cat), n in alarm_rows]) if alarm_rows else _empty("Alarms"),
    ]  # fmt: skip
    return (
        "<!doctype html><html lang='en'><head><meta charset='utf-8'><title>Production report</title>"
        f"<style>{_CSS}</style></head>"
        f"<body>{''.join(sections)}</body></html>"
    )


def write_html(
    out: Path, detail: Detail, groups, lot_rows, group_by: str, selection: Selection, source, **kw
) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        render_html(detail, groups, lot_rows, group_by, selection, str(source), **kw), encoding="utf-8"
    )
    return out
