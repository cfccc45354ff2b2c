"""Stopping a child process within a bounded time: wait, then terminate, then kill."""

from __future__ import annotations

from . import arraywire


def join_or_kill(process, grace_s: float) -> None:
    """Wait ``grace_s`` for ``process`` (a started ``multiprocessing`` process) to exit, then
    SIGTERM it and wait a second, then SIGKILL it and wait a second. Never raises for a process that is gone."""
    process.join(grace_s)
    if process.is_alive():
        process.terminate()
        process.join(1.0)
    if process.is_alive():
        process.kill()
        process.join(1.0)


def stop_over_pipe(process, conn, grace_s: float = 1.0) -> None:
    """Ask a worker to stop (an arraywire ``{"kind": "stop"}`` on its pipe), close the pipe, then
    :func:`join_or_kill` it. Never raises: the worker may be dead, its pipe broken."""
    try:
        conn.send_bytes(arraywire.encode({"kind": "stop"}))
    except Exception:
        pass
    try:
        conn.close()
    except Exception:
        pass
    if process is not None and process.pid is not None:  # a process never started has nothing to stop
        join_or_kill(process, grace_s)
