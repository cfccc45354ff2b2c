"""Stopping a child process within a bounded time: wait, then terminate, then kill."""

from __future__ import annotations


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
