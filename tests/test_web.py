"""The web app: its data layer (recordings, catalog, colour maps) and, in headless Chromium, the page."""

from __future__ import annotations

import socket
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from bvcf.data.recording import (CameraImages, Recording, RecordingError, SceneObject, load_recording,
                                 recording_name)
from bvcf.web.catalog import Catalog
from bvcf.web.colors import CONTROL_COLOR, VISION_COLOR, depth_image, weight_colors

STEPS = 60


def synthetic_recording(method: str = "bvcf", seed: int = 7, steps: int = STEPS) -> Recording:
    """A recording whose images, paths and diagnostics all change with the step."""
    t = np.arange(steps, dtype=np.float32)
    tcp = np.zeros((steps, 7), np.float32)
    tcp[:, 0], tcp[:, 1], tcp[:, 2], tcp[:, 3] = -0.1 + 0.002 * t, 0.001 * t, 0.3 - 0.003 * t, 1.0
    qpos = np.zeros((steps, 8), np.float32)
    qpos[:, 1] = -1.2 + 0.01 * t
    image_steps = np.arange(0, steps, 5)
    rgb = np.zeros((len(image_steps), 16, 16, 3), np.uint8)
    rgb[:] = (image_steps * 4 % 256).astype(np.uint8)[:, None, None, None]
    depth = np.full((len(image_steps), 16, 16), 500, np.uint16) + image_steps[:, None, None].astype(np.uint16)
    box = SceneObject("cube-0", np.array([[0, 0, 0], [0.03, 0, 0], [0, 0.03, 0], [0, 0, 0.03]], np.float32),
                      np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]], np.int32),
                      np.array([0.9, 0.2, 0.2, 1.0], np.float32),
                      np.tile(np.array([-0.1, 0.0, 0.02, 1, 0, 0, 0], np.float32), (steps, 1)))
    events = {"object_push": (t % 20 == 10), "arm_push": (t >= 30) & (t < 36), "occluded": t < 5}
    w_v = 0.5 + 0.4 * np.sin(t / 7.0)
    attention = np.random.default_rng(seed).dirichlet(np.ones(4), size=(steps, 2, 4)).astype(np.float32)
    return Recording(
        meta=dict(method=method, task="UR5eGrasp-v1", disturbance="moderate", seed=seed, success=True,
                  completion_time=2.5, path_deviation=8.0, peak_contact_force=12.0, control_dt=0.05,
                  joint_names=["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
                               "wrist_2_joint", "wrist_3_joint", "left_finger_joint", "right_finger_joint"]),
        qpos=qpos, tcp=tcp, ft_wrench=np.random.default_rng(0).normal(size=(steps, 6)).astype(np.float32),
        action=np.zeros((steps, 7), np.float32), path_deviation=(2.0 + t).astype(np.float32),
        success=t > steps - 5, reference_path=np.array([[-0.1, 0, 0.3], [-0.1, 0, 0.05]], np.float32),
        robot_base=np.array([-0.55, 0, 0, 1, 0, 0, 0], np.float32), events=events,
        diagnostics=dict(w_v=w_v.astype(np.float32), w_c=(1 - w_v).astype(np.float32),
                         sigma_v=np.full(steps, 0.8, np.float32), sigma_c=np.full(steps, 0.6, np.float32),
                         attention=attention),
        objects=[box], images={"wrist_camera": CameraImages(image_steps, rgb, depth)})


def test_recording_round_trips_and_indexes_by_step(tmp_path):
    original = synthetic_recording()
    path = original.save(tmp_path / "recordings" / recording_name("bvcf", "UR5eGrasp-v1", "moderate", 7))
    loaded = load_recording(path)
    assert len(loaded) == STEPS and loaded.meta == original.meta
    np.testing.assert_array_equal(loaded.tcp, original.tcp)
    np.testing.assert_array_equal(loaded.diagnostics["attention"], original.diagnostics["attention"])
    np.testing.assert_array_equal(loaded.objects[0].faces, original.objects[0].faces)
    images = loaded.images["wrist_camera"]
    assert images.index_at(0) == 0 and images.index_at(4) == 0 and images.index_at(5) == 1
    assert images.index_at(STEPS + 100) == len(images.steps) - 1
    assert loaded.clamp_step(-3) == 0 and loaded.clamp_step(10_000) == STEPS - 1
    np.testing.assert_array_equal(loaded.event_steps("object_push"), [10, 30, 50])
    np.testing.assert_array_equal(loaded.event_steps("arm_push"), [30])
    assert not list(tmp_path.rglob("*.tmp"))


def test_missing_corrupt_and_foreign_recordings_raise_naming_the_file(tmp_path):
    with pytest.raises(RecordingError, match="nowhere.h5"):
        load_recording(tmp_path / "nowhere.h5")
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    with pytest.raises(RecordingError, match="bad.h5"):
        load_recording(bad)
    import h5py

    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["schema"] = 99
    with pytest.raises(RecordingError, match="schema 99"):
        load_recording(tmp_path / "other.h5")


def test_catalog_indexes_recordings_and_keeps_the_unreadable_apart(tmp_path):
    folder = tmp_path / "run" / "recordings"
    for method in ("bvcf", "dvs"):
        synthetic_recording(method).save(folder / recording_name(method, "UR5eGrasp-v1", "moderate", 7))
    synthetic_recording("bvcf", seed=8).save(folder / recording_name("bvcf", "UR5eGrasp-v1", "moderate", 8))
    (folder / "broken.h5").write_bytes(b"\x00" * 64)
    catalog = Catalog(tmp_path)
    assert catalog.values("method") == ["bvcf", "dvs"]
    assert catalog.values("seed", method="bvcf") == [7, 8]
    assert catalog.values("seed", method="dvs") == [7]
    assert list(catalog.errors) == [folder / "broken.h5"]
    entry = catalog.find("dvs", "UR5eGrasp-v1", "moderate", 7)
    assert catalog.load(entry).meta["method"] == "dvs"
    assert catalog.find("dvs", "UR5eGrasp-v1", "moderate", 8) is None


def test_weight_colour_map_runs_from_control_blue_to_vision_orange():
    colors = weight_colors(np.array([0.0, 1.0, 0.5, np.nan, 3.0]))
    np.testing.assert_array_equal(colors[0], np.round(CONTROL_COLOR * 255))
    np.testing.assert_array_equal(colors[1], np.round(VISION_COLOR * 255))
    np.testing.assert_array_equal(colors[4], colors[1])  # clipped
    assert colors[3][0] == colors[3][1] == colors[3][2]  # grey where there is no weight
    assert colors.dtype == np.uint8


def test_depth_images_and_the_attention_heatmaps_named_after_the_nodes():
    from bvcf.model.gat_tf import NODE_NAMES
    from bvcf.web.plots import attention_figure

    depth = np.array([[0, 400], [600, 800]], np.uint16)
    image = depth_image(depth)
    assert image.shape == (2, 2, 3) and image[0, 0].tolist() == [0, 0, 0]
    assert image[0, 1].sum() < image[1, 1].sum()  # near is dark
    fig = attention_figure(np.eye(4)[None].repeat(3, 0))
    assert len(fig.data) == 3 and all(list(h.x) == list(NODE_NAMES) == list(h.y) for h in fig.data)
    assert fig.layout.coloraxis.cmin == 0 and fig.layout.coloraxis.cmax == 1  # one colour scale for every head
    assert fig.layout.coloraxis.colorbar.title.text == "attention"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def web_app(runs: Path, results: Path | None = None):
    """A WebApp over ``runs`` (and ``results``) on a free local port, closed with its server afterwards."""
    import viser

    from bvcf.web.app import WebApp

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    app = WebApp(server, runs, results)
    try:
        yield app
    finally:
        app.close()
        server.stop()


def test_a_port_in_use_is_refused_naming_it(tmp_path):
    from bvcf.web.__main__ import WebConfig, serve

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(OSError, match=f"port {port}"):
            serve(WebConfig(runs=tmp_path, port=port))


CHROMIUM = Path("/usr/bin/chromium")
MARKUP_METHOD = '<iframe srcdoc="<script>parent.window.__xss = 1</script>"></iframe>'


@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium (scripts/setup.sh installs it)")
def test_page_shows_the_scene_and_follows_the_timeline(tmp_path):
    from playwright.sync_api import sync_playwright

    from bvcf.web.__main__ import WebConfig, serve

    folder = tmp_path / "runs" / "eval" / "recordings"
    for method in ("bvcf", "dvs"):
        synthetic_recording(method).save(folder / recording_name(method, "UR5eGrasp-v1", "moderate", 7))
    (folder / "corrupt.h5").write_bytes(b"garbage")
    # stored XSS: markup in a recording's metadata must reach the page as text
    hostile = synthetic_recording(MARKUP_METHOD, seed=8)
    hostile.meta["task"] = '<img src=x onerror="window.__xss = 2">'
    hostile.save(folder / "hostile.h5")
    port = _free_port()
    started = time.monotonic()
    server, app = serve(WebConfig(runs=tmp_path / "runs", port=port))
    try:
        assert app.primary is not None and time.monotonic() - started < 10
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(CHROMIUM),
                                                 args=["--no-sandbox", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(f"http://127.0.0.1:{port}")
            page.wait_for_selector("canvas", timeout=60_000)
            for text in ("Play", "Rescan recordings", "Compare with"):
                page.get_by_text(text, exact=True).first.wait_for(timeout=30_000)
            page.get_by_text("Run live", exact=True).first.wait_for(state="attached")  # in the folded Live folder
            page.get_by_text("corrupt.h5").first.wait_for(timeout=30_000)  # the error is in the page
            page.wait_for_selector(".js-plotly-plot .shapelayer path", timeout=30_000)
            app.method.value = MARKUP_METHOD  # show the hostile recording, then come back
            page.get_by_text("window.__xss = 1", exact=False).first.wait_for(timeout=30_000)
            time.sleep(1.0)
            assert page.evaluate("window.__xss") is None, "markup from a recording ran in the page"
            assert page.eval_on_selector_all("iframe, img[onerror]", "els => els.length") == 0
            app.method.value = "bvcf"
            page.wait_for_selector(".js-plotly-plot .shapelayer path", timeout=30_000)

            def images() -> list[str]:
                return page.eval_on_selector_all("img", "els => els.map(e => e.src)")

            def cursor() -> list[str]:
                return page.eval_on_selector_all(".js-plotly-plot .shapelayer path",
                                                 "els => els.map(e => e.getAttribute('d'))")

            before_images, before_cursor = images(), cursor()
            slider = page.get_by_role("slider").first
            slider.focus()
            slider.press("End")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and (images() == before_images or cursor() == before_cursor):
                time.sleep(0.25)
            assert app.step.value == STEPS - 1
            assert images() != before_images, "the camera images did not follow the timeline"
            assert cursor() != before_cursor, "the plots' cursor did not follow the timeline"
            page.get_by_text(f"step {STEPS - 1} of {STEPS - 1}").first.wait_for(timeout=10_000)
            # the attention heatmaps are labelled with the graph's nodes and carry a colour scale
            ticks = page.eval_on_selector_all(".js-plotly-plot .xtick text, .js-plotly-plot .ytick text",
                                              "els => els.map(e => e.textContent)")
            assert {"visual", "joint", "force", "control"} <= set(ticks), ticks
            assert page.eval_on_selector_all(".js-plotly-plot .colorbar", "els => els.length") >= 1
            # the timeline plots' titles do not overlap one another
            boxes = page.eval_on_selector_all(
                ".js-plotly-plot .annotation-text", "els => els.filter(e => /^(fusion weights|uncertainty|path"
                " deviation|wrist force)/.test(e.textContent)).map(e => { const r = e.getBoundingClientRect();"
                " return [r.top, r.bottom]; })")
            boxes.sort()
            assert len(boxes) == 4 and all(a[1] <= b[0] for a, b in zip(boxes, boxes[1:])), boxes
            page.screenshot(path=str(tmp_path / "web.png"))
            # the timeline opens in its own wide view (viser's expand button on a plot)
            timeline = page.locator(".mantine-Paper-root", has=page.locator(".js-plotly-plot", has_text="wrist force"))
            panel_width = timeline.last.bounding_box()["width"]
            timeline.last.hover()
            timeline.last.locator(".mantine-ActionIcon-root").click()
            expanded = page.locator(".mantine-Modal-content .js-plotly-plot").first
            expanded.wait_for(timeout=30_000)
            page.wait_for_function("document.querySelectorAll('.mantine-Modal-content .annotation-text').length >= 4",
                                   timeout=30_000)
            width = expanded.bounding_box()["width"]
            assert width >= 1.5 * panel_width and width >= 600, (width, panel_width)
            titles = page.eval_on_selector_all(
                ".mantine-Modal-content .annotation-text", "els => els.map(e => { const r = e.getBoundingClientRect();"
                " return [r.top, r.bottom]; })")
            titles.sort()
            assert all(a[1] <= b[0] for a, b in zip(titles, titles[1:])), titles
            browser.close()
        assert (tmp_path / "web.png").stat().st_size > 10_000
    finally:
        app.close()
        server.stop()


def test_live_mode_runs_a_checkpoint_and_saves_what_it_showed(tmp_path):
    import dataclasses

    from bvcf.data.demonstrations import CollectConfig, collect
    from bvcf.data.recording import find_recordings
    from bvcf.train import TrainConfig, train

    demos = collect(CollectConfig(task="UR5eGrasp-v1", episodes=1, obs_mode="rgbd", camera_size=32,
                                  out=tmp_path / "demos")).trajectory_path
    run = tmp_path / "runs" / "tiny"
    train(dataclasses.replace(TrainConfig(), demo_path=demos, dagger_rounds=0, camera_size=32, epochs=1, batch_size=2, window=4,
                              run_dir=run, eval_episodes=0))
    with web_app(tmp_path / "runs") as app:
        assert app.checkpoint.value == str(run / "checkpoint.pt")
        app._live(run / "checkpoint.pt", "none", seed=5)
        assert app.live_status.content.startswith("live run done"), app.live_status.content
        (saved,) = find_recordings(tmp_path / "runs" / "live")
        assert app.primary is not None and len(app.primary) == app.primary.meta["steps"]
        assert app.primary.meta["live"] and app.primary.meta["seed"] == 5
        assert app.catalog.find("bvcf", "UR5eGrasp-v1", "none", 5).path == saved


def test_the_sweep_view_lists_the_sweeps_and_plots_each_knob_with_every_method(tmp_path):
    from bvcf.sweep import SweepConfig, write_outputs

    rows = [dict(method=method, task="UR5eGrasp-v1", knob=knob, scale=scale, successes=s, trials=10, rate=s / 10,
                 ci_low=max(0.0, s / 10 - 0.2), ci_high=min(1.0, s / 10 + 0.2), values="{}")
            for method, base in (("expert", 10), ("<b>bvcf</b>", 8)) for knob in ("delay", "occlusion")
            for scale, s in ((0.0, base), (1.0, base - 4), (2.0, base - 8))]
    out = tmp_path / "results" / "sweep"
    (out / "trials").mkdir(parents=True)
    (out / "UR5eGrasp-v1.json").write_text("{}")
    write_outputs(SweepConfig(methods=("expert", "<b>bvcf</b>"), knobs=("delay", "occlusion"), out=out), rows)
    (tmp_path / "runs").mkdir()
    with web_app(tmp_path / "runs", tmp_path / "results") as app:
        assert app._sweeps() == [str(out / "UR5eGrasp-v1.csv")]
        app.sweep_pick.value = str(out / "UR5eGrasp-v1.csv")
        app._show_sweep()
        traces = app.sweep_plot.figure.data
        assert len(traces) == 4 and {t.name for t in traces} == {"expert", "&lt;b&gt;bvcf&lt;/b&gt;"}
        expert_delay = next(t for t in traces if t.name == "expert")
        assert list(expert_delay.y) == [100.0, 60.0, 20.0]
        assert "12 cells" in app.sweep_note.content


def test_the_learning_curve_view_lists_the_tables_and_plots_a_line_per_run(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from bvcf.curves import CurvesConfig, main as write_curves

    runs = []
    for name, rates in (("<b>a&", (0.2, 0.5, 0.6)), ("b", (0.1, 0.7, 0.7))):
        run = tmp_path / "runs" / name
        writer = SummaryWriter(str(run / "tb"))
        for step, rate in zip((100, 200, 300), rates):
            writer.add_scalar("eval/success_rate", rate, step)
        writer.close()
        runs.append(run)
    out = tmp_path / "results" / "curves"
    write_curves(CurvesConfig(runs=tuple(runs), out=out))
    with web_app(tmp_path / "runs", tmp_path / "results") as app:
        assert app._curve_tables() == [str(out / "curves.csv")]
        app.curves_pick.value = str(out / "curves.csv")
        app._show_curves()
        traces = app.curves_plot.figure.data
        assert len(traces) == 2 and [round(y) for y in traces[1].y] == [10, 70, 70]
        assert "&lt;b&gt;a&amp;" in traces[0].name and "<b>" not in traces[0].name  # escaped
        assert "2 runs, 6 points" in app.curves_note.content
        app.curves_pick.value = str(tmp_path / "elsewhere.csv")
        app._show_curves()
        assert "refused" in app.curves_note.content
