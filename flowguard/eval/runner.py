"""Fan-out of rollout tasks (serial, a spawn process pool, or Ray) with resume."""

from __future__ import annotations

import os
import sys
import time
from typing import Callable, Optional, Sequence

from ..errors import ConfigError
from .context import RunContext
from .rollout import run_rollout
from .store import RolloutStore
from .tasks import RolloutTask


def choose_executor(executor: str, workers: int, address: Optional[str]) -> str:
    """``"auto"``: Ray for an ``address`` or ``workers > 1`` when installed, else a process pool; serial for 1 worker."""
    if executor != "auto":
        if executor not in ("ray", "process", "serial"):
            raise ConfigError(f"executor must be auto, ray, process or serial; got {executor!r}")
        return executor
    try:
        import ray  # noqa: F401
        has_ray = True
    except ImportError:
        has_ray = False
    if address:
        if not has_ray:
            raise ConfigError("--address needs Ray: pip install 'flowguard[cluster]'")
        return "ray"
    if workers <= 1:
        return "serial"
    return "ray" if has_ray else "process"


def execute(tasks: Sequence[RolloutTask], ctx: RunContext, store: RolloutStore, *, workers: int = 1,
            executor: str = "auto", address: Optional[str] = None, resume: bool = False, progress: bool = True,
            worker: Callable = run_rollout) -> dict:
    """Run every task not yet in ``store``; each finished row is written as soon as it arrives.

    Args:
        tasks: the rollouts (duplicates by task id are run once).
        ctx: how workers reach the models.
        store: the rollout store.
        workers: parallel workers (CPUs of the local Ray instance or the process pool).
        executor: "auto", "ray", "process" or "serial" (see :func:`choose_executor`).
        address: an existing Ray cluster (``ray.init(address=...)``).
        resume: skip task ids already finished; without it a non-empty store is an error.
            A store whose rollouts were made under another ``ctx.fingerprint()`` (a changed
            checkpoint, tracker, Gate TOML or calibration) is an error either way.
        worker: the task function (``run_rollout``; tests inject others).

    Returns:
        ``{"executor", "ran", "skipped", "errors", "wall_s", "rollouts_per_min"}``.
    """
    unique = list({t.task_id: t for t in tasks}.values())
    store.bind(ctx.fingerprint())
    done = store.done_ids()
    if done and not resume:
        mine = done & {t.task_id for t in unique}
        if mine:
            raise ConfigError(f"{store.root} already holds {len(mine)} of these rollouts; pass --resume to continue "
                              f"(or choose another --data directory)")
    todo = [t for t in unique if t.task_id not in done]
    kind = choose_executor(executor, workers, address)
    bar = _bar(len(todo), progress)
    errors = []

    def sink(row):
        store.write(row)
        if row.get("error"):
            errors.append(f"{row['task_id']}: {row['error']}")
        bar.update(1)

    t0 = time.perf_counter()
    payload = [(t.to_dict(), ctx.to_dict()) for t in todo]
    if todo:
        if kind == "serial":
            for args in payload:
                sink(worker(*args))
        elif kind == "process":
            _run_pool(worker, payload, workers, sink)
        else:
            _run_ray(worker, payload, workers, address, ctx.app_dir, sink)
    bar.close()
    wall = time.perf_counter() - t0
    return {"executor": kind, "ran": len(todo), "skipped": len(unique) - len(todo), "errors": errors,
            "wall_s": wall, "rollouts_per_min": 60.0 * len(todo) / wall if todo and wall > 0 else float("nan")}


def _bar(total: int, progress: bool):
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is None or not progress:
        class _Null:
            def update(self, n): ...
            def close(self): ...
        return _Null()
    return tqdm(total=total, unit="rollout", file=sys.stderr, dynamic_ncols=True)


def _run_pool(worker, payload, workers, sink) -> None:
    import concurrent.futures
    import multiprocessing

    # spawn: torch and MuJoCo are not fork-safe once initialised in the parent.
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(worker, *args) for args in payload]
        for f in concurrent.futures.as_completed(futures):
            sink(f.result())


def _run_ray(worker, payload, workers, address, app_dir, sink) -> None:
    from ..errors import require

    ray = require("ray", "cluster")
    started = not ray.is_initialized()
    if started:
        env = {"env_vars": {"PYTHONPATH": os.pathsep.join([app_dir, os.environ.get("PYTHONPATH", "")]),
                            "OMP_NUM_THREADS": "1"}}
        if address:
            # A remote cluster does not share this disk: ship the checkout (checkpoint included).
            env["working_dir"] = app_dir
            env["excludes"] = [".git", "evaluation", "**/__pycache__", "*.parquet"]
            ray.init(address=address, runtime_env=env, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env=env)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(worker)
        pending = [remote.remote(*args) for args in payload]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                sink(ray.get(r))
    finally:
        if started:
            ray.shutdown()
