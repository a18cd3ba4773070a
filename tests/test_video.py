"""Rollout videos: an episode recording to a browser-playable mp4 (python -m bvcf.replay --mp4, the web app's
download), bvcf.evaluate --video filming trials as they run, and clear errors on bad input."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from bvcf.data.video import MIN_FRAME_HEIGHT, Mp4Writer, side_by_side, video_name, write_mp4
from bvcf.replay import ReplayDriftError, main, recording_video

TASK, LEVEL, SEED, STEPS, STRIDE = "UR5eGrasp-v1", "strong", 3, 12, 5


def read_video(path) -> tuple[dict, np.ndarray]:
    """(ffmpeg's description of the stream, the frames (N, H, W, 3) uint8) of an mp4."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    width, height = meta["size"]
    return meta, np.stack([np.frombuffer(frame, np.uint8).reshape(height, width, 3) for frame in reader])


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """The privileged expert's first ``STEPS`` steps on ``SEED`` at ``strong`` (pushes, light drift, image
    noise), recorded at 32 x 32 with an image every ``STRIDE`` steps."""
    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.rollout import PrivilegedExpertPolicy, record_episode

    env = ManiSkillTorchRLEnv(TASK, camera_size=32, disturbance=LEVEL, seed=SEED)
    try:
        steps = []
        *_, path, _ = record_episode(env, PrivilegedExpertPolicy(env), SEED,
                                     tmp_path_factory.mktemp("runs") / "recordings", dict(method="expert", task=TASK),
                                     LEVEL, image_stride=STRIDE, on_step=steps.append,
                                     should_stop=lambda: len(steps) >= STEPS)
    finally:
        env.close()
    return path


def test_frames_of_any_size_make_an_even_sized_h264_yuv420p_mp4(tmp_path):
    wrist, scene = np.full((8, 8, 3), 200, np.uint8), np.full((17, 17, 3), 50, np.uint8)
    frame = side_by_side([wrist, scene])
    assert frame.shape == (17, 33, 3)  # the wrist image at the largest whole factor, centred
    path = write_mp4([frame] * 5, tmp_path / "v.mp4", fps=20)
    meta, frames = read_video(path)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p") and meta["fps"] == 20
    assert len(frames) == 5 and frames.shape[1] >= MIN_FRAME_HEIGHT and frames.shape[1] % 2 == frames.shape[2] % 2 == 0
    with pytest.raises(ValueError, match="frame 1 is"), Mp4Writer(tmp_path / "w.mp4", fps=20) as writer:
        writer.append(frame)
        writer.append(wrist)
    assert not list(tmp_path.glob("w.mp4*"))  # a video that failed leaves nothing behind
    with pytest.raises(ValueError, match="frame rate"):
        Mp4Writer(tmp_path / "x.mp4", fps=float("inf"))


def test_a_recorded_episode_becomes_an_mp4_with_a_frame_per_step(recording, tmp_path):
    from bvcf.data.recording import load_recording

    recorded = load_recording(recording)
    video = recording_video(recording, tmp_path / "episode.mp4")
    assert video.frames == len(recorded) == STEPS and video.drift_m == 0.0 and not video.drifted
    meta, frames = read_video(video.path)
    assert meta["codec"] == "h264" and len(frames) == STEPS
    # at each recorded step the wrist (left) and scene (right) images are the recorded ones, up to compression
    factor = frames.shape[1] // 32
    for camera, column in (("wrist_camera", 0), ("scene_camera", 1)):
        images = recorded.images[camera]
        for k, step in enumerate(images.steps):
            shown = frames[step, factor // 2::factor, column * 32 * factor + factor // 2::factor][:32, :32]
            error = np.abs(shown.astype(int) - images.rgb[k].astype(int)).mean()
            assert error < 4, (camera, step, error)  # a neighbouring step differs by several times this


def test_the_replay_command_writes_the_mp4_and_reports_bad_input_in_one_line(recording, tmp_path, capsys):
    out = tmp_path / "cli.mp4"
    main(["--mp4", str(out), str(recording), "--camera-size", "48"])
    assert f"{out}: {STEPS} frames" in capsys.readouterr().out
    assert len(read_video(out)[1]) == STEPS
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("actions", data=np.zeros((3, 7)))
    for path, message in ((tmp_path / "missing.h5", "no such recording"), (foreign, "recording schema")):
        with pytest.raises(SystemExit) as stop:
            main(["--mp4", str(tmp_path / "bad.mp4"), str(path)])
        err = capsys.readouterr().err
        assert stop.value.code == 1 and str(path) in err and message in err and len(err.splitlines()) == 1, err
    assert not list(tmp_path.glob("bad.mp4*"))


def test_a_recording_the_simulation_does_not_reproduce_is_refused_unless_allowed(recording, tmp_path):
    edited = tmp_path / "recordings" / recording.name
    edited.parent.mkdir()
    shutil.copy(recording, edited)
    with h5py.File(edited, "r+") as f:
        action = f["action"][()]
        action[3, :3] = [0.8, -0.8, 0.8]  # another command than the one the recorded path followed
        f["action"][...] = action
    with pytest.raises(ReplayDriftError, match="departed up to"):
        recording_video(edited, tmp_path / "drifted.mp4")
    assert not (tmp_path / "drifted.mp4").exists()
    video = recording_video(edited, tmp_path / "drifted.mp4", allow_drift=True)
    assert video.drifted and video.drift_m > 0.001 and video.path.is_file()


def test_evaluate_films_the_first_trials_of_each_cell_as_they_run(tmp_path):
    from bvcf.data.recording import load_recording
    from bvcf.evaluate import EVAL_SEED_START, EvaluateConfig, evaluate, resolved

    with pytest.raises(ValueError, match="--video must be >= 0"):
        resolved(EvaluateConfig(video=-1, runs=tmp_path))
    results = evaluate(EvaluateConfig(methods=("expert",), tasks=(TASK,), levels=("none",), trials=1, runs=tmp_path,
                                      out=tmp_path / "evaluation", camera_size=32, video=1))
    (trial,) = results["trials"]
    (filmed,) = (tmp_path / "evaluation" / "videos").iterdir()
    assert filmed.name == video_name("expert", TASK, "none", EVAL_SEED_START)
    frames = read_video(filmed)[1]
    assert len(frames) == trial["steps"] == len(load_recording(tmp_path / "evaluation" / trial["recording"]))


def test_the_web_app_sends_the_selected_recording_as_an_mp4(recording, tmp_path):
    import viser

    from bvcf.web.app import WebApp
    from bvcf.web.download import download_name
    from test_web import _free_port

    assert download_name(tmp_path / 'a<b> "c".h5') == "a_b___c_.mp4"

    class Browser:
        def __init__(self):
            self.sent = []

        def send_file_download(self, filename, content, save_immediately=False):
            self.sent.append((filename, content))

    runs = tmp_path / "runs"
    (runs / "recordings").mkdir(parents=True)
    shutil.copy(recording, runs / "recordings" / recording.name)
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    app = WebApp(server, runs)
    try:
        browser = Browser()
        app._start_download(browser)
        app.download_thread.join(300)
        assert app.download_status.content.startswith("sent"), app.download_status.content
        ((name, content),) = browser.sent
        assert name == recording.with_suffix(".mp4").name
        (tmp_path / name).write_bytes(content)
        assert len(read_video(tmp_path / name)[1]) == STEPS
    finally:
        app.close()
        server.stop()
