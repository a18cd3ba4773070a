"""The web app's plots over time: fusion weights, uncertainty, trajectory error and wrist force, with the
disturbance events marked and a cursor at the current step."""

from __future__ import annotations

from typing import Optional

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from bvcf.data.recording import Recording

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
    fig = make_subplots(rows=4, cols=1, shared_xaxes=True, vertical_spacing=0.04,
                        subplot_titles=("fusion weights", "uncertainty", "trajectory error (mm)", "wrist force (N)"))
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
        fig.add_trace(go.Scatter(x=t, y=recording.trajectory_error[::stride], name=f"error {label}", mode="lines",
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
    fig.update_layout(height=620, margin=dict(l=40, r=10, t=30, b=30), legend=dict(font=dict(size=9)),
                      showlegend=True)
    fig.update_xaxes(title_text="time (s)", row=4, col=1)
    return fig
