"""The web app's plots: over time (fusion weights, uncertainty, trajectory error and wrist force, with the
disturbance events marked and a cursor at the current step), and GAT-TF's attention at one step."""

from __future__ import annotations

from typing import Optional

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from bvcf.data.recording import Recording
from bvcf.model.gat_tf import NODE_NAMES

from .markup import html_text

PLOT_POINTS = 1500  # at most this many points per plotted series
EVENT_STYLE = {"object_push": "rgba(214,39,40,0.9)", "arm_push": "rgba(255,127,14,0.25)",
               "occluded": "rgba(120,120,120,0.18)"}


def series(recording: Recording, name: str) -> Optional[np.ndarray]:
    values = recording.diagnostics.get(name)
    return None if values is None else np.asarray(values, dtype=np.float64).reshape(len(recording), -1)[:, 0]


def cursor_shape(x: float) -> dict:
    return dict(type="line", xref="x", yref="paper", x0=x, x1=x, y0=0, y1=1, line=dict(color="black", width=2),
                name="cursor")


def timeline_figure(primary: Recording, compare: Optional[Recording], step: int) -> go.Figure:
    """Four stacked plots over time, disturbance events of ``primary`` marked, a cursor at ``step``."""
    fig = make_subplots(rows=4, cols=1, shared_xaxes=True, vertical_spacing=0.09,
                        subplot_titles=("fusion weights", "uncertainty", "path deviation (mm)", "wrist force (N)"))
    fig.update_annotations(font_size=12, yshift=4)  # the titles sit in the gaps, clear of the curves
    for recording, dash, tag in ((primary, "solid", ""), (compare, "dot", " (compare)")):
        if recording is None:
            continue
        stride = max(1, len(recording) // PLOT_POINTS)
        t = recording.time[::stride]
        label = html_text(recording.meta.get("method", "?")) + tag
        for row, names in ((1, ("w_v", "w_c")), (2, ("sigma_v", "sigma_c"))):
            for name in names:
                values = series(recording, name)
                if values is not None:
                    fig.add_trace(go.Scatter(x=t, y=values[::stride], name=f"{name} {label}", mode="lines",
                                             line=dict(dash=dash)), row=row, col=1)
        fig.add_trace(go.Scatter(x=t, y=recording.path_deviation[::stride], name=f"path deviation {label}", mode="lines",
                                 line=dict(dash=dash)), row=3, col=1)
        for axis, name in enumerate("xyz"):
            fig.add_trace(go.Scatter(x=t, y=recording.ft_wrench[::stride, axis], name=f"F{name} {label}",
                                     mode="lines", line=dict(dash=dash)), row=4, col=1)
    dt = float(primary.meta.get("control_dt", 0.05))
    shapes = []  # laid out at once: plotly's add_vrect/add_vline cost ~0.5 s each on stacked subplots
    for name, color in EVENT_STYLE.items():
        for start, end in primary.event_intervals(name):
            if name == "object_push":
                shapes.append(dict(type="line", xref="x", yref="paper", x0=start * dt, x1=start * dt, y0=0, y1=1,
                                   line=dict(color=color, width=1, dash="dash")))
            else:
                shapes.append(dict(type="rect", xref="x", yref="paper", x0=start * dt, x1=end * dt, y0=0, y1=1,
                                   fillcolor=color, line_width=0, layer="below"))
    shapes.append(cursor_shape(primary.clamp_step(step) * dt))
    fig.update_layout(shapes=shapes)
    fig.update_layout(height=760, margin=dict(l=40, r=10, t=30, b=30),
                      legend=dict(font=dict(size=9), orientation="h", y=-0.08), showlegend=True)
    fig.update_xaxes(title_text="time (s)", row=4, col=1)
    return fig


def attention_figure(attention: np.ndarray) -> go.Figure:
    """(heads, N, N) graph attention at one step -> a heatmap per head, two to a row: row i is the node that
    attends, column j the node it attends to (eq. 15), both named after the graph's nodes, on one colour
    scale from 0 to 1 (each row sums to 1)."""
    attention = np.asarray(attention, dtype=np.float64)
    heads, nodes = attention.shape[0], attention.shape[-1]
    names = list(NODE_NAMES) if nodes == len(NODE_NAMES) else [f"node {k}" for k in range(nodes)]
    cols = min(2, heads)
    rows = -(-heads // cols)
    fig = make_subplots(rows=rows, cols=cols, subplot_titles=[f"head {k + 1}" for k in range(heads)],
                        horizontal_spacing=0.2, vertical_spacing=0.22)
    for k in range(heads):
        fig.add_trace(go.Heatmap(z=attention[k], x=names, y=names, coloraxis="coloraxis",
                                 hovertemplate="%{y} attends to %{x}: %{z:.2f}<extra></extra>"),
                      row=k // cols + 1, col=k % cols + 1)
    fig.update_yaxes(autorange="reversed", tickfont=dict(size=9))
    fig.update_xaxes(tickfont=dict(size=9), tickangle=-40)
    fig.update_annotations(font_size=11)
    fig.update_layout(coloraxis=dict(colorscale="Magma", cmin=0.0, cmax=1.0,
                                     colorbar=dict(title=dict(text="attention", side="right"), thickness=10)),
                      height=240 * rows + 40, margin=dict(l=10, r=10, t=30, b=10))
    return fig


SWEEP_COLUMNS = ("method", "knob", "scale", "successes", "trials", "rate", "ci_low", "ci_high")
"""the columns of a ``python -m bvcf.sweep`` csv that the sweep view reads"""


def _table_rows(path, columns: tuple[str, ...], kind: str, numbers: dict) -> list[dict]:
    """The rows of a csv that must have ``columns``, with ``numbers`` (column -> type) converted; ValueError
    naming the file for a csv that is not a ``kind`` table."""
    import csv

    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(f"{path}: not a {kind} table (no {', '.join(missing)} column)")
        try:
            return [dict(row, **{name: convert(row[name]) for name, convert in numbers.items()}) for row in reader]
        except ValueError as error:
            raise ValueError(f"{path}: a row that is not numbers where numbers go ({error})") from None


def read_sweep(path) -> list[dict]:
    """The rows of a sweep csv (``python -m bvcf.sweep``); ValueError for a csv that is not one."""
    return _table_rows(path, SWEEP_COLUMNS, "sweep", dict(scale=float, rate=float, ci_low=float, ci_high=float,
                                                             successes=int, trials=int))


def sweep_figure(rows: list[dict]) -> go.Figure:
    """Success (%) against each knob's scale (1 = strong), a panel per knob, a line per method with its Wilson
    95% interval as error bars."""
    knobs = list(dict.fromkeys(r["knob"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    cols = min(3, max(1, len(knobs)))
    nrows = max(1, -(-len(knobs) // cols))
    fig = make_subplots(rows=nrows, cols=cols, subplot_titles=[html_text(k.replace("_", " ")) for k in knobs],
                        horizontal_spacing=0.08, vertical_spacing=0.18)
    palette = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf")
    for k, knob in enumerate(knobs):
        for m, method in enumerate(methods):
            cell = sorted((r for r in rows if r["knob"] == knob and r["method"] == method), key=lambda r: r["scale"])
            if not cell:
                continue
            rate = [100 * r["rate"] for r in cell]
            fig.add_trace(go.Scatter(
                x=[r["scale"] for r in cell], y=rate, mode="lines+markers", name=html_text(method),
                legendgroup=html_text(method), showlegend=k == 0, line=dict(color=palette[m % len(palette)]),
                error_y=dict(type="data", symmetric=False, array=[100 * r["ci_high"] - y for r, y in zip(cell, rate)],
                             arrayminus=[y - 100 * r["ci_low"] for r, y in zip(cell, rate)], thickness=1),
                hovertemplate="scale %{x}: %{y:.0f}%<extra></extra>"), row=k // cols + 1, col=k % cols + 1)
    fig.update_yaxes(range=[-3, 103], title_text="success %", col=1)
    fig.update_xaxes(title_text="scale (1 = strong)", row=nrows)
    fig.update_layout(height=260 * nrows + 60, margin=dict(l=40, r=10, t=30, b=40),
                      legend=dict(orientation="h", y=-0.12, font=dict(size=10)))
    return fig


CURVE_COLUMNS = ("run", "method", "task", "step", "success_rate")
"""the columns of a ``python -m bvcf.curves`` csv that the learning-curve view reads"""


def read_curves(path) -> list[dict]:
    """The points of a learning-curve csv (``python -m bvcf.curves``); ValueError for a csv that is not one."""
    return _table_rows(path, CURVE_COLUMNS, "learning-curve", dict(step=int, success_rate=float))


def curves_figure(points: list[dict]) -> go.Figure:
    """Validation success (%) against training steps, a panel per task, a line per run."""
    tasks = list(dict.fromkeys(p["task"] for p in points)) or [""]
    fig = make_subplots(rows=1, cols=len(tasks), subplot_titles=[html_text(t) for t in tasks],
                        horizontal_spacing=0.08)
    for k, task in enumerate(tasks):
        for run in dict.fromkeys(p["run"] for p in points if p["task"] == task):
            line = sorted((p for p in points if p["run"] == run and p["task"] == task), key=lambda p: p["step"])
            name = html_text(f"{line[0]['method']} ({run.rstrip('/').split('/')[-1]})")
            fig.add_trace(go.Scatter(x=[p["step"] for p in line], y=[100 * p["success_rate"] for p in line],
                                     mode="lines+markers", name=name,
                                     hovertemplate="step %{x}: %{y:.0f}%<extra></extra>"), row=1, col=k + 1)
    fig.update_yaxes(range=[-3, 103], title_text="validation success %", col=1)
    fig.update_xaxes(title_text="training step (PPO: frames)")
    fig.update_layout(height=340, margin=dict(l=40, r=10, t=30, b=40),
                      legend=dict(orientation="h", y=-0.25, font=dict(size=10)))
    return fig

