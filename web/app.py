"""The viser app: replay episode recordings (or a live rollout) of any method in the browser.

Layout: the 3-D scene holds the UR5e (the URDF the simulator loads, through
viser's URDF support), the task's bodies, the reference path (grey) and the
executed TCP path coloured by the vision weight w_v (blue: control carries
the fusion, orange: vision does). A second episode of another method on the
same seed can be shown beside it. The side panel has the episode picker, the
timeline (slider, play/pause, speed), the cameras' RGB and depth, the GAT-TF
attention of each head, plots over time of w_v/w_c, sigma_v/sigma_c,
trajectory error and the wrist force with disturbance events marked and a
cursor at the current step, the live mode, a download of the selected
episode as an mp4, the disturbance sweeps of ``python -m bvcf.sweep``
(success against each knob alone, a panel per knob) and the learning curves
of ``python -m bvcf.curves`` (validation success against training steps).

Modules: :mod:`.scene` (one episode in the 3-D scene), :mod:`.plots` (the
plots over time), :mod:`.live` (the live rollout), :mod:`.download` (the
mp4), this one (the panel and playback), :mod:`.catalog`, :mod:`.colors` and
:mod:`.markup` beside them.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np
import plotly.graph_objects as go
import viser

from bvcf.data.recording import Recording, RecordingError
from bvcf.model.gat_tf import NODE_NAMES
from bvcf.tasks.disturbances import DEFAULT_LEVEL, PRESETS, level_disturbance

from .catalog import Catalog, Entry
from .colors import depth_image, upscale
from .download import send_video
from .live import run_live
from .markup import plain
from .plots import attention_figure, curves_figure, read_curves, read_sweep, series, sweep_figure, timeline_figure
from .scene import SLOT_OFFSET, EpisodeView

IMAGE_PIXELS = 192  # camera images are shown at least this wide, pixels kept sharp
PLAY_TICK_S = 0.05
PLOT_REFRESH_S = 0.3  # the plots' cursor follows playback at most this often
NO_COMPARISON = "(none)"
NO_SWEEP = "(no sweep found)"
NO_CURVES = "(no learning curves found)"
LIVE_LEVELS = (DEFAULT_LEVEL, *PRESETS)
"""the live run's disturbance choices: the task's own preset first"""


def _number(value) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else float("nan")


class WebApp:
    def __init__(self, server: viser.ViserServer, runs: Path, results: Optional[Path] = None):
        self.server = server
        self.catalog = Catalog(runs)
        self.runs = Path(runs)
        self.results = Path(results) if results is not None else None
        self.lock = threading.RLock()
        self.views = [EpisodeView(server, 0, np.zeros(3)), EpisodeView(server, 1, SLOT_OFFSET)]
        self.primary: Optional[Recording] = None
        self.compare: Optional[Recording] = None
        self.playing = False
        self.plot_step = -1
        self.figure: Optional[go.Figure] = None
        self.live_stop = threading.Event()
        self.live_thread: Optional[threading.Thread] = None
        self.download_thread: Optional[threading.Thread] = None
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
            self.download = gui.add_button("Download mp4")
            self.download_status = gui.add_markdown("")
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
            self.attention = gui.add_plotly(go.Figure(), aspect=1.0)
        with gui.add_folder("Plots"):
            self.plot = gui.add_plotly(go.Figure(), aspect=0.7)
        with gui.add_folder("Disturbance sweeps", expand_by_default=False):
            self.sweep_pick = gui.add_dropdown("Sweep", self._sweeps() or [NO_SWEEP])
            self.sweep_note = gui.add_markdown("")
            self.sweep_plot = gui.add_plotly(go.Figure(), aspect=0.8)
        with gui.add_folder("Learning curves", expand_by_default=False):
            self.curves_pick = gui.add_dropdown("Curves", self._curve_tables() or [NO_CURVES])
            self.curves_note = gui.add_markdown("")
            self.curves_plot = gui.add_plotly(go.Figure(), aspect=0.6)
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
        self.download.on_click(lambda event: self._start_download(event.client))
        self.step.on_update(lambda _: self._show_step(self.step.value))
        self.play.on_click(lambda _: self._toggle_play())
        self.live_run.on_click(lambda _: self._start_live())
        self.sweep_pick.on_update(lambda _: self._show_sweep())
        self.curves_pick.on_update(lambda _: self._show_curves())
        self.live_stop_button.on_click(lambda _: self.live_stop.set())

    def _sweeps(self) -> list[str]:
        """The sweep tables (``python -m bvcf.sweep``) under the runs and results folders."""
        roots = [self.runs] + ([self.results] if self.results is not None else [])
        found = [path for root in roots if root.is_dir() for path in root.glob("**/*.csv")
                 if (path.parent / "trials").is_dir() and path.with_suffix(".json").is_file()]
        return [str(path) for path in sorted(set(found))]

    def _curve_tables(self) -> list[str]:
        """The learning-curve tables (``python -m bvcf.curves``) under the runs and results folders."""
        roots = [self.runs] + ([self.results] if self.results is not None else [])
        found = [path for root in roots if root.is_dir() for path in root.glob("**/curves.csv")
                 if (path.parent / "README.md").is_file()]
        return [str(path) for path in sorted(set(found))]

    def _picked_table(self, pick, listed: list[str], none: str, note, read):
        """The rows of the table a dropdown picks, read by ``read``; None (the reason in ``note``) for the
        placeholder, a value not listed (a client can send any value for a dropdown) or an unreadable file."""
        if pick.value == none:
            return None
        if pick.value not in listed:
            note.content = "refused: that is not one of the tables listed here"
            return None
        try:
            return read(pick.value)
        except (OSError, ValueError) as error:
            note.content = f"**unreadable**: {plain(error)}"
            return None

    def _show_curves(self) -> None:
        points = self._picked_table(self.curves_pick, self._curve_tables(), NO_CURVES, self.curves_note, read_curves)
        if points is None:
            return
        runs = len({p["run"] for p in points})
        self.curves_note.content = (f"{plain(runs)} runs, {plain(len(points))} points: validation success "
                                    f"against training steps")
        self.curves_plot.figure = curves_figure(points)

    def _show_sweep(self) -> None:
        rows = self._picked_table(self.sweep_pick, self._sweeps(), NO_SWEEP, self.sweep_note, read_sweep)
        if rows is None:
            return
        trials = sorted({r["trials"] for r in rows})
        self.sweep_note.content = (f"{plain(len(rows))} cells, {plain('/'.join(map(str, trials)))} trials each; "
                                   f"scale 1 is `strong`'s setting of the knob, every other knob off")
        self.sweep_plot.figure = sweep_figure(rows)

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
                    f"{len(r)} steps, completion {_number(m.get('completion_time')):.2f} s, path deviation "
                    f"{_number(m.get('path_deviation')):.1f} mm, peak force "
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
                self.attention.figure = attention_figure(attention[t])
                self.attention_note.content = (f"{attention.shape[1]} heads, step {t}; rows attend to columns, "
                                               f"nodes: {', '.join(NODE_NAMES)}")
            else:
                self.attention_note.content = f"{plain(r.meta.get('method', 'this method'))} has no graph attention"
            values = {name: series(r, name) for name in ("w_v", "w_c", "sigma_v", "sigma_c", "V")}
            shown = ", ".join(f"{k} {v[t]:.3f}" for k, v in values.items() if v is not None)
            events = ", ".join(plain(name) for name, flags in r.events.items() if flags[t]) or "none"
            self.readout.content = (f"t = {r.time[t]:.2f} s (step {t} of {len(r) - 1}); {shown}; "
                                    f"path deviation {r.path_deviation[t]:.1f} mm; events: {events}")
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

    # download -------------------------------------------------------------------
    def _simulating(self) -> Optional[str]:
        """What holds the simulator now (one episode runs in it at a time), None when nothing does."""
        if self.live_thread is not None and self.live_thread.is_alive():
            return "a live run is going; Stop it first"
        if self.download_thread is not None and self.download_thread.is_alive():
            return "a video is being made; wait for it"
        return None

    def _start_download(self, client) -> None:
        """Make the selected episode's mp4 in the background and send it to ``client``, who clicked."""
        busy = self._simulating()
        if client is None or busy:
            self.download_status.content = busy or ""
            return
        with self.lock:
            entry = self._entry(self.method.value)
        if entry is None:
            self.download_status.content = "no recording selected"
            return
        self.download_thread = threading.Thread(target=send_video, args=(self, entry.path, client), daemon=True,
                                                name="download")
        self.download_thread.start()

    # live -----------------------------------------------------------------------
    def _start_live(self) -> None:
        busy = self._simulating()
        if busy:
            self.live_status.content = busy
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
        run_live(self, checkpoint, level, seed)

    def close(self) -> None:
        self.closed = True
        self.live_stop.set()
