"""A spawned worker process that holds one object and runs its methods on request: the CPU side of
``--num-envs`` (batched episodes, parallel collection), since ManiSkill's CPU simulation holds one scene per
process."""

from __future__ import annotations

import traceback

import torch


class WorkerError(RuntimeError):
    """A worker process failed or died; the message holds its traceback."""


def _serve(conn, factory, args: tuple) -> None:
    """The worker's loop: ``factory(*args)``, then ("method", arg) -> ("ok", its result) until "close";
    ("error", traceback) on an exception."""
    torch.set_num_threads(1)
    try:
        target = factory(*args)
        conn.send(("ok", None))
        while True:
            method, arg = conn.recv()
            if method == "close":
                target.close()
                conn.send(("ok", None))
                return
            conn.send(("ok", getattr(target, method)(arg)))
    except Exception:  # noqa: BLE001  the driver raises it with the worker's traceback
        conn.send(("error", traceback.format_exc()))


class WorkerProcess:
    """``factory(*args)`` (picklable) built in a spawned process named ``name``; :meth:`send` a method call,
    :meth:`receive` its result (a :class:`WorkerError` if it failed)."""

    def __init__(self, context, name: str, factory, *args):
        self.name = name
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_serve, args=(child, factory, args), daemon=True, name=name)
        self.process.start()
        child.close()

    def send(self, method: str, arg=None) -> None:
        self.conn.send((method, arg))

    def receive(self):
        try:
            status, value = self.conn.recv()
        except EOFError:
            raise WorkerError(f"{self.name} died (exit code {self.process.exitcode})") from None
        if status == "error":
            raise WorkerError(f"{self.name} failed:\n{value}")
        return value

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.send("close")
                self.conn.poll(30) and self.conn.recv()
            except (OSError, EOFError):
                pass
        self.process.join(5)
        if self.process.is_alive():
            self.process.terminate()
        self.conn.close()
