"""The viser app: replay episode recordings (or a live rollout) of any method in the browser.

Layout: the 3-D scene holds the UR5e (the URDF the simulator loads, through
viser's URDF support), the task's bodies, the reference path (grey) and the
executed TCP path coloured by the vision weight w_v (blue: control carries
the fusion, orange: vision does). A second episode of another method on the
same seed can be shown beside it. The side panel has the episode picker, the
timeline (slider, play/pause, speed), the cameras' RGB and depth, the GAT-TF
attention of each head, plots over time of w_v/w_c, sigma_v/sigma_c,
trajectory error and the wrist force with disturbance events marked and a
cursor at the current step, and the live mode.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np
import plotly.graph_objects as go
import viser
from plotly.subplots import make_subplots
from viser.extras import ViserUrdf

from bvcf.agents.ur5e.urdf import urdf_path
from bvcf.data.recording import Recording, RecordingError
from bvcf.model.gat_tf import NODE_NAMES
from bvcf.tasks.disturbances import DEFAULT_LEVEL, PRESETS, level_disturbance

from .catalog import Catalog, Entry
from .colors import attention_strip, depth_image, upscale, weight_colors
from .markup import html_text, plain

SLOT_OFFSET = np.array([0.0, 1.4, 0.0])  # m between the two episodes of a side-by-side view
PLOT_POINTS = 1500  # at most this many points per plotted series
IMAGE_PIXELS = 192  # camera images are shown at least this wide, pixels kept sharp
PLAY_TICK_S = 0.05
PLOT_REFRESH_S = 0.3  # the plots' cursor follows playback at most this often
EVENT_STYLE = {"object_push": "rgba(214,39,40,0.9)", "arm_push": "rgba(255,127,14,0.25)",
               "occluded": "rgba(120,120,120,0.18)"}
NO_COMPARISON = "(none)"
LIVE_LEVELS = (DEFAULT_LEVEL, *PRESETS)
"""the live run's disturbance choices: the task's own preset first"""


def _series(recording: Recording, name: str) -> Optional[np.ndarray]:
    values = recording.diagnostics.get(name)
    return None if values is None else np.asarray(values, dtype=np.float64).reshape(len(recording), -1)[:, 0]


def _number(value) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else float("nan")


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
                values = _series(recording, name)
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


class EpisodeView:
    """One recording in the 3-D scene, under ``/slot<k>``, shifted by ``offset``."""

    def __init__(self, server: viser.ViserServer, slot: int, offset: np.ndarray):
        self.server, self.root, self.offset = server, f"/slot{slot}", offset
        self._forget()

    def _forget(self) -> None:
        """No scene nodes: the state before the first ``show`` and after ``clear``."""
        self.recording: Optional[Recording] = None
        self.robot: Optional[ViserUrdf] = None
        self.base = None
        self.objects: dict[str, object] = {}
        self.path = self.reference = self.tcp_marker = None
        self.joint_order: list[int] = []

    def show(self, recording: Recording) -> None:
        scene = self.server.scene
        names = sorted(o.name for o in recording.objects)
        if self.robot is None:
            self.base = scene.add_frame(f"{self.root}/robot", show_axes=False)
            self.robot = ViserUrdf(self.server, Path(urdf_path()), root_node_name=f"{self.root}/robot")
        if sorted(self.objects) != names:
            for handle in self.objects.values():
                handle.remove()
            self.objects = {o.name: scene.add_mesh_simple(f"{self.root}/objects/{o.name}", o.vertices, o.faces,
                                                          color=tuple(int(255 * c) for c in o.color[:3]),
                                                          opacity=float(o.color[3]) if o.color[3] < 1 else None)
                            for o in recording.objects}
        self.base.position = recording.robot_base[:3] + self.offset
        self.base.wxyz = recording.robot_base[3:7]
        if self.reference is not None:
            self.reference.remove()
        path = recording.reference_path
        if len(path) >= 2:
            segments = np.stack([path[:-1], path[1:]], 1) + self.offset
            self.reference = scene.add_line_segments(f"{self.root}/reference_path", segments,
                                                     colors=(150, 150, 150), thickness=4, thickness_units="screen")
        if self.tcp_marker is None:
            self.tcp_marker = scene.add_icosphere(f"{self.root}/tcp", radius=0.008, color=(20, 20, 20))
        names = recording.meta.get("joint_names", [])
        self.joint_order = [names.index(j) if j in names else -1 for j in self.robot.get_actuated_joint_names()]
        self.recording = recording

    def set_step(self, step: int) -> None:
        r = self.recording
        if r is None:
            return
        t = r.clamp_step(step)
        q = r.qpos[t]
        self.robot.update_cfg(np.array([q[i] if i >= 0 else 0.0 for i in self.joint_order]))
        for obj in r.objects:
            self.objects[obj.name].position = obj.poses[t, :3] + self.offset
            self.objects[obj.name].wxyz = obj.poses[t, 3:7]
        self.tcp_marker.position = r.tcp[t, :3] + self.offset
        if self.path is not None:
            self.path.remove()
            self.path = None
        if t >= 1:
            points = r.tcp[: t + 1, :3] + self.offset
            segments = np.stack([points[:-1], points[1:]], 1)
            w_v = _series(r, "w_v")
            colors = weight_colors(w_v[1 : t + 1] if w_v is not None else np.full(t, np.nan))
            self.path = self.server.scene.add_line_segments(
                f"{self.root}/tcp_path", segments, colors=np.repeat(colors[:, None], 2, 1), thickness=6,
                thickness_units="screen")

    def clear(self) -> None:
        for handle in [*self.objects.values(), self.path, self.reference, self.tcp_marker]:
            if handle is not None:
                handle.remove()
        if self.robot is not None:
            self.robot.remove()
            self.base.remove()
        self._forget()


class WebApp:
    def __init__(self, server: viser.ViserServer, runs: Path):
        self.server = server
        self.catalog = Catalog(runs)
        self.runs = Path(runs)
        self.lock = threading.RLock()
        self.views = [EpisodeView(server, 0, np.zeros(3)), EpisodeView(server, 1, SLOT_OFFSET)]
        self.primary: Optional[Recording] = None
        self.compare: Optional[Recording] = None
        self.playing = False
        self.plot_step = -1
        self.figure: Optional[go.Figure] = None
        self.live_stop = threading.Event()
        self.live_thread: Optional[threading.Thread] = None
        self.closed = False
        self.picking = False  # dropdowns being narrowed: their callbacks wait for the end
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.75, -1.1, 0.85)
        server.initial_camera.look_at = (-0.15, 0.2, 0.1)
        server.scene.add_grid("/ground", width=3, height=3, position=(0.0, 0.0, 0.0))
        self._build_gui()
        self._refresh_picker()
        threading.Thread(target=self._play_loop, daemon=True, name="playback").start()

    # panel ----------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        with gui.add_folder("Episode"):
            self.method = gui.add_dropdown("Method", ["-"])
            self.task = gui.add_dropdown("Task", ["-"])
            self.level = gui.add_dropdown("Disturbance", ["-"])
            self.seed = gui.add_dropdown("Seed", ["-"])
            self.compare_method = gui.add_dropdown("Compare with", [NO_COMPARISON])
            self.reload = gui.add_button("Rescan recordings")
            self.summary = gui.add_markdown("")
            self.error = gui.add_markdown("")
        with gui.add_folder("Timeline"):
            self.step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self.play = gui.add_button("Play")
            self.speed = gui.add_slider("Speed", min=0.25, max=8.0, step=0.25, initial_value=1.0)
            self.readout = gui.add_markdown("")
        with gui.add_folder("Cameras"):
            blank = np.zeros((64, 64, 3), np.uint8)
            self.images = {("wrist_camera", "rgb"): gui.add_image(blank, label="wrist RGB"),
                           ("wrist_camera", "depth"): gui.add_image(blank, label="wrist depth"),
                           ("scene_camera", "rgb"): gui.add_image(blank, label="scene RGB"),
                           ("scene_camera", "depth"): gui.add_image(blank, label="scene depth")}
        with gui.add_folder("GAT-TF attention"):
            self.attention_note = gui.add_markdown("")
            self.attention = gui.add_image(np.zeros((24, 24, 3), np.uint8), label="heads")
        with gui.add_folder("Plots"):
            self.plot = gui.add_plotly(go.Figure(), aspect=0.7)
        with gui.add_folder("Live", expand_by_default=False):
            self.checkpoint = gui.add_dropdown("Checkpoint", self._checkpoints() or ["(none found)"])
            self.live_level = gui.add_dropdown("Disturbance", LIVE_LEVELS)
            self.live_seed = gui.add_number("Seed", initial_value=200_000, step=1)
            self.live_run = gui.add_button("Run live")
            self.live_stop_button = gui.add_button("Stop")
            self.live_status = gui.add_markdown("")

        for dropdown in (self.method, self.task, self.level, self.seed, self.compare_method):
            dropdown.on_update(lambda _: None if self.picking else self._refresh_picker())
        self.reload.on_click(lambda _: self._rescan())
        self.step.on_update(lambda _: self._show_step(self.step.value))
        self.play.on_click(lambda _: self._toggle_play())
        self.live_run.on_click(lambda _: self._start_live())
        self.live_stop_button.on_click(lambda _: self.live_stop.set())

    def _checkpoints(self) -> list[str]:
        """The checkpoints under ``--runs``; the live mode runs only one of these (a client can send any
        value for the dropdown)."""
        found = sorted(str(p) for p in self.runs.rglob("checkpoint.pt")) if self.runs.is_dir() else []
        self.listed_checkpoints = set(found)
        return found

    def _rescan(self) -> None:
        self.catalog.refresh()
        self.checkpoint.options = self._checkpoints() or ["(none found)"]
        self._refresh_picker()

    @staticmethod
    def _choose(dropdown, options: list[str]) -> None:
        options = options or ["-"]
        keep = dropdown.value if dropdown.value in options else options[0]
        dropdown.options = options
        dropdown.value = keep

    def _refresh_picker(self) -> None:
        """Narrow each dropdown to what the ones above it allow, then show the selection."""
        with self.lock:
            self.picking = True
            try:
                c = self.catalog
                self._choose(self.method, c.values("method"))
                self._choose(self.task, c.values("task", method=self.method.value))
                self._choose(self.level, c.values("disturbance", method=self.method.value, task=self.task.value))
                seeds = c.values("seed", method=self.method.value, task=self.task.value, disturbance=self.level.value)
                self._choose(self.seed, [str(s) for s in seeds])
                others = []
                if self.seed.value != "-":
                    others = [m for m in c.values("method", task=self.task.value, disturbance=self.level.value,
                                                  seed=int(self.seed.value)) if m != self.method.value]
                self._choose(self.compare_method, [NO_COMPARISON, *others])
            finally:
                self.picking = False
            self._load_selection()

    def _entry(self, method: str) -> Optional[Entry]:
        if self.seed.value == "-":
            return None
        return self.catalog.find(method, self.task.value, self.level.value, int(self.seed.value))

    def _show_errors(self, extra: str = "") -> None:
        lines = ([f"**Could not open** {plain(extra)}"] if extra else []) + [
            f"- unreadable: {plain(Path(p).name)} ({plain(message.split(': ', 1)[-1])})"
            for p, message in self.catalog.errors.items()]
        self.error.content = "\n".join(lines)

    def _load_selection(self) -> None:
        with self.lock:
            entry = self._entry(self.method.value)
            if entry is None:
                self.summary.content = (f"No recordings under {plain(self.runs)}. `python -m bvcf.train` writes "
                                        f"them to `<run-dir>/recordings/`; the Live folder runs a checkpoint.")
                self._show_errors()
                return
            try:
                primary = self.catalog.load(entry)
            except RecordingError as error:
                self._show_errors(str(error))
                return
            compare = None
            if self.compare_method.value != NO_COMPARISON:
                other = self._entry(self.compare_method.value)
                if other is not None:
                    try:
                        compare = self.catalog.load(other)
                    except RecordingError as error:
                        self._show_errors(str(error))
            self._show_errors()
            self.show(primary, compare)

    # showing --------------------------------------------------------------------
    def show(self, primary: Recording, compare: Optional[Recording] = None, step: int = 0) -> None:
        """Put ``primary`` (and ``compare`` beside it) in the scene at ``step``."""
        with self.lock:
            self.primary, self.compare = primary, compare
            self.views[0].show(primary)
            if compare is not None:
                self.views[1].show(compare)
            else:
                self.views[1].clear()
            self.summary.content = self._summary(primary, compare)
            self.step.max = max(len(primary) - 1, 1)
            self.plot_step = -1
            self.figure = None
            step = primary.clamp_step(step)
            if self.step.value != step:
                self.step.value = step  # its callback shows the step
            else:
                self._show_step(step)

    @staticmethod
    def _summary(primary: Recording, compare: Optional[Recording]) -> str:
        def line(r: Recording) -> str:
            m = r.meta
            outcome = "success" if m.get("success") else "failure"
            return (f"**{plain(m.get('method', '?'))}** on {plain(m.get('task', '?'))} "
                    f"({plain(m.get('disturbance', '?'))}, seed {plain(m.get('seed', '?'))}): {outcome}, "
                    f"{len(r)} steps, completion {_number(m.get('completion_time')):.2f} s, trajectory error "
                    f"{_number(m.get('trajectory_error')):.1f} mm, peak force "
                    f"{_number(m.get('peak_contact_force')):.1f} N")
        text = line(primary)
        if compare is not None:
            text += "\n\nbeside it (+y): " + line(compare)
        return text

    def _show_step(self, step: int) -> None:
        with self.lock:
            r = self.primary
            if r is None:
                return
            t = r.clamp_step(int(step))
            for view in self.views:
                if view.recording is not None:
                    view.set_step(t)
            for (camera, kind), handle in self.images.items():
                images = r.images.get(camera)
                if images is None or not len(images.steps):
                    continue
                k = images.index_at(t)
                image = images.rgb[k] if kind == "rgb" else depth_image(images.depth[k])
                handle.image = upscale(image, IMAGE_PIXELS)
            attention = r.diagnostics.get("attention")
            if attention is not None:
                self.attention.image = attention_strip(attention[t])
                self.attention_note.content = (f"{attention.shape[1]} heads, step {t}; rows attend to columns, "
                                               f"nodes: {', '.join(NODE_NAMES)}")
            else:
                self.attention_note.content = f"{plain(r.meta.get('method', 'this method'))} has no graph attention"
            values = {name: _series(r, name) for name in ("w_v", "w_c", "sigma_v", "sigma_c", "V")}
            shown = ", ".join(f"{k} {v[t]:.3f}" for k, v in values.items() if v is not None)
            events = ", ".join(plain(name) for name, flags in r.events.items() if flags[t]) or "none"
            self.readout.content = (f"t = {r.time[t]:.2f} s (step {t} of {len(r) - 1}); {shown}; "
                                    f"error {r.trajectory_error[t]:.1f} mm; events: {events}")
            if not self.playing:
                self._refresh_plot(t)

    def _refresh_plot(self, t: int) -> None:
        if self.primary is None or t == self.plot_step:
            return
        if self.figure is None:
            self.figure = timeline_figure(self.primary, self.compare, t)
        else:
            x = t * float(self.primary.meta.get("control_dt", 0.05))
            self.figure.layout.shapes[-1].update(x0=x, x1=x)  # the cursor is the last shape
        self.plot.figure = self.figure
        self.plot_step = t

    # playback -------------------------------------------------------------------
    def _toggle_play(self) -> None:
        with self.lock:
            if self.primary is None:
                return
            if not self.playing and self.step.value >= len(self.primary) - 1:
                self.step.value = 0
            self.playing = not self.playing
            self.play.label = "Pause" if self.playing else "Play"

    def _play_loop(self) -> None:
        position = 0.0
        last_plot = 0.0
        while not self.closed:
            time.sleep(PLAY_TICK_S)
            with self.lock:
                r = self.primary
                if not self.playing or r is None:
                    position = float(self.step.value)
                    if r is not None and self.plot_step != self.step.value and not self.playing:
                        self._refresh_plot(int(self.step.value))
                    continue
                position += self.speed.value * PLAY_TICK_S / float(r.meta.get("control_dt", 0.05))
                if position >= len(r) - 1:
                    position = len(r) - 1
                    self.playing = False
                    self.play.label = "Play"
                self.step.value = int(position)
                now = time.monotonic()
                if now - last_plot > PLOT_REFRESH_S or not self.playing:
                    self._refresh_plot(int(position))
                    last_plot = now

    # live -----------------------------------------------------------------------
    def _start_live(self) -> None:
        if self.live_thread is not None and self.live_thread.is_alive():
            self.live_status.content = "a live run is going; Stop it first"
            return
        checkpoint = self.checkpoint.value
        if checkpoint not in self.listed_checkpoints:
            self.live_status.content = "refused: that is not one of the checkpoints listed here"
            return
        if not Path(checkpoint).is_file():
            self.live_status.content = (f"no checkpoint to run (`python -m bvcf.train` writes one under "
                                        f"{plain(self.runs)}); Rescan recordings")
            return
        if self.live_level.value not in LIVE_LEVELS:
            self.live_status.content = "refused: unknown disturbance level"
            return
        level = level_disturbance(self.live_level.value)
        self.live_stop.clear()
        self.live_thread = threading.Thread(target=self._live, args=(Path(checkpoint), level, int(self.live_seed.value)),
                                            daemon=True, name="live")
        self.live_thread.start()

    def _live(self, checkpoint: Path, level: Optional[str], seed: int) -> None:
        # the simulator and the policies load on the first live run: the app shows recordings without them
        from bvcf.checkpoint import load_policy
        from bvcf.data.recording import EpisodeRecorder
        from bvcf.envs import POLICY_CAMERA_SIZE, ManiSkillTorchRLEnv
        from bvcf.rollout import level_name as level_of, record_episode

        try:
            self.live_status.content = f"loading {plain(checkpoint)} ..."
            policy, identity = load_policy(checkpoint)
            task = identity["task"]
            env = ManiSkillTorchRLEnv(task, camera_size=int(identity.get("camera_size", POLICY_CAMERA_SIZE)),
                                      seed=seed, disturbance=level)
            meta = dict(method=identity["method"], task=task, checkpoint=str(checkpoint), live=True)
            recorder = EpisodeRecorder(env, dict(meta, disturbance=level_of(env, level), seed=seed), image_stride=1)
            last = [0.0]

            def on_step(t: int) -> None:
                now = time.monotonic()
                if now - last[0] < 0.2:
                    return
                last[0] = now
                with self.lock:
                    self.playing = False
                    self.show(recorder.finish(), None, step=t)
                    self.live_status.content = (f"live: {plain(identity['method'])} on {plain(task)}, seed {seed}, "
                                                f"step {t + 1}")

            success, _, steps, out, _ = record_episode(env, policy, seed, self.runs / "live" / "recordings", meta,
                                                       level, on_step=on_step, should_stop=self.live_stop.is_set,
                                                       recorder=recorder)
            recording = recorder.finish()
            env.close()
            with self.lock:
                self.show(recording, None, step=len(recording) - 1)
                self.catalog.refresh()
            self.live_status.content = (f"live run done: {'success' if success else 'failure'} after {steps} steps; "
                                        f"saved to {plain(out)}")
        except Exception as error:  # shown in the page; the server keeps serving
            self.live_status.content = f"live run failed: {plain(type(error).__name__)}: {plain(error)}"

    def close(self) -> None:
        self.closed = True
        self.live_stop.set()
