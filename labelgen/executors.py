"""The local executor: scenes in parallel worker processes on this machine.

Public: :func:`run_scenes_local`.

Scenes run in parallel with joblib (loky processes). Each worker process loads the adapter and
the depth model once (cached per process, see :mod:`labelgen.scene_task`) and labels whole
scenes, each writing its shard, verdict table and record atomically. The driver
(:mod:`labelgen.build`) decides which scenes to label; this module only runs them.
"""

from __future__ import annotations

import threading
from typing import Any

from labelgen.scene_task import BuildRequest, SceneJob, SceneResult, build_scene_task

__all__ = ["run_scenes_local"]


class _BarQueue:
    """In-process stand-in for the progress queue."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def run_scenes_local(req: BuildRequest, jobs: list[SceneJob], bar: Any) -> list[SceneResult]:
    """Label ``jobs`` with ``req.workers`` processes (in-process for one worker or one scene)."""
    if req.workers <= 1 or len(jobs) <= 1:
        queue = _BarQueue(bar)
        return [build_scene_task(req, job, queue) for job in jobs]
    return _run_parallel(req, jobs, bar)


def _run_parallel(req: BuildRequest, jobs: list[SceneJob], bar: Any) -> list[SceneResult]:
    import multiprocessing

    from joblib import Parallel, delayed

    manager = multiprocessing.Manager()
    queue = manager.Queue()
    stop = threading.Event()

    def pump() -> None:
        while not stop.is_set() or not queue.empty():
            try:
                n = queue.get(timeout=0.1)
            except Exception:  # noqa: BLE001 - queue.Empty
                continue
            bar.update(n)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    try:
        run = Parallel(n_jobs=min(req.workers, len(jobs)), backend="loky", return_as="generator_unordered")
        results = list(run(delayed(build_scene_task)(req, job, queue) for job in jobs))
    finally:
        stop.set()
        thread.join(timeout=5)
        manager.shutdown()
    order = {job.scene.id: i for i, job in enumerate(jobs)}
    return sorted(results, key=lambda r: order[r.scene])
