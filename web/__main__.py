"""``python -m bvcf.web --runs runs/``: serve the web app (127.0.0.1:8080 unless told otherwise)."""

from __future__ import annotations

import contextlib
import functools
import ipaddress
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
_SERVE_PATCH = threading.Lock()


@dataclass
class WebConfig:
    runs: Path = Path("runs")
    """folder searched (at any depth) for <run>/recordings/*.h5 and checkpoints"""
    results: Path = Path("results")
    """folder searched (with --runs) for the disturbance sweeps of python -m bvcf.sweep"""
    host: str = "127.0.0.1"
    """interface to serve on; 0.0.0.0 exposes the app to the network (then name the address browsers use
    with --allow-origin)"""
    port: int = 8080
    allow_origin: tuple[str, ...] = ()
    """more page origins whose websocket connections are accepted, e.g. http://mybox:8080"""


def port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def allowed_origins(config: WebConfig) -> list[str]:
    """The page origins whose websocket connections are accepted: the app's own host and port (every
    loopback spelling of it when it serves on loopback) and ``--allow-origin``. A page from any other
    origin, which a browser would let connect to any local port, is refused at the handshake."""
    hosts = [config.host]
    try:
        loopback = ipaddress.ip_address(config.host).is_loopback
    except ValueError:
        loopback = config.host == "localhost"
    if loopback:
        hosts += LOOPBACK_NAMES
    return list(dict.fromkeys([*(f"http://{h}:{config.port}" for h in hosts), *config.allow_origin]))


@contextlib.contextmanager
def websocket_origins(origins: list[str]):
    """viser 1.1 accepts a websocket from any origin and has no option for it; while the server starts,
    its ``websockets`` serve call gets ``origins``, so the websockets library answers 403 to others."""
    import websockets.asyncio.server as ws_server

    with _SERVE_PATCH:
        original = ws_server.serve
        ws_server.serve = functools.partial(original, origins=origins)
        try:
            yield
        finally:
            ws_server.serve = original


def serve(config: WebConfig):
    """Start the server and the app; returns (server, app)."""
    import viser

    from .app import WebApp

    if not 0 < config.port < 65536:
        raise ValueError(f"--port must be in 1..65535, got {config.port}")
    if not port_free(config.host, config.port):
        raise OSError(f"port {config.port} on {config.host} is in use; choose another with --port")
    if not config.runs.exists():
        raise FileNotFoundError(f"{config.runs}: no such folder (python -m bvcf.train writes runs/train/recordings)")
    with websocket_origins(allowed_origins(config)):
        server = viser.ViserServer(host=config.host, port=config.port, label="BVCF", verbose=False)
    return server, WebApp(server, config.runs, config.results)


def main(config: WebConfig) -> None:
    server, app = serve(config)
    print(f"BVCF web app on http://{config.host}:{config.port} ({len(app.catalog.entries)} recordings under "
          f"{config.runs}, {len(app.catalog.errors)} unreadable); Ctrl-C stops it")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        app.close()
        server.stop()


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, WebConfig)
