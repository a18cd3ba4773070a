"""The web app's video download: the selected recording as an mp4, sent to the browser that asked for it.

The video is :func:`bvcf.replay.recording_video`'s, the one ``python -m bvcf.replay --mp4`` writes: the
episode simulated again from its seed and recorded actions, the wrist and the scene camera side by side.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

from .markup import plain

_UNSAFE_NAME_CHARACTERS = re.compile(r"[^A-Za-z0-9._+-]")


def download_name(recording: Path) -> str:
    """The file name the browser saves the video of ``recording`` under: its name with ``.mp4``, every
    character other than letters, digits and ``._+-`` replaced by ``_``."""
    return _UNSAFE_NAME_CHARACTERS.sub("_", Path(recording).stem) + ".mp4"


def send_video(app, recording: Path, client) -> None:
    """Make the video of ``recording`` and send it to ``client`` (a viser ``ClientHandle``); ``app``'s (a
    :class:`~bvcf.web.app.WebApp`) download status line says how it went, errors included."""
    # the simulator loads on the first download: the app shows recordings without it
    from bvcf.replay import recording_video

    name = download_name(recording)
    try:
        app.download_status.content = f"making {plain(name)} (the episode is simulated again) ..."
        with tempfile.TemporaryDirectory(prefix="bvcf-video-") as folder:
            video = recording_video(recording, Path(folder) / name)
            content = video.path.read_bytes()
        client.send_file_download(name, content, save_immediately=True)
        app.download_status.content = f"sent {plain(name)}: {video.frames} frames"
    except Exception as error:  # shown in the page; the server keeps serving
        app.download_status.content = f"no video: {plain(type(error).__name__)}: {plain(error)}"
