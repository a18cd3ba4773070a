"""``python -m bvcf.web --runs runs/``: serve the web app (127.0.0.1:8080 unless told otherwise)."""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass
from pathlib import Path

import tyro


@dataclass
class WebConfig:
    runs: Path = Path("runs")
    """folder searched (at any depth) for <run>/recordings/*.h5 and checkpoints"""
    host: str = "127.0.0.1"
    """interface to serve on; 0.0.0.0 exposes the app to the network"""
    port: int = 8080


def port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def serve(config: WebConfig):
    """Start the server and the app; returns (server, app)."""
    import viser

    from .app import WebApp

    if not 0 < config.port < 65536:
        raise SystemExit(f"--port must be in 1..65535, got {config.port}")
    if not port_free(config.host, config.port):
        raise SystemExit(f"port {config.port} on {config.host} is in use; choose another with --port")
    if not config.runs.exists():
        raise SystemExit(f"{config.runs}: no such folder (python -m bvcf.train writes runs/train/recordings)")
    server = viser.ViserServer(host=config.host, port=config.port, label="BVCF", verbose=False)
    return server, WebApp(server, config.runs)


def main(config: WebConfig) -> None:
    server, app = serve(config)
    print(f"BVCF web app on http://{config.host}:{config.port} ({len(app.catalog.entries)} recordings under "
          f"{config.runs}); Ctrl-C stops it")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        app.close()
        server.stop()


if __name__ == "__main__":
    main(tyro.cli(WebConfig))
