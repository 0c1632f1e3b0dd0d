"""The local executor: scenes in parallel worker processes on this machine, surviving dying workers.

Public: :func:`run_scenes_local`, ``DEFAULT_MAX_ATTEMPTS``.

Scenes run in loky worker processes (joblib's process pool). Each worker loads the adapter and the
depth model once (cached per process, see :mod:`labelgen.scene_task`) and labels whole scenes,
each writing its shard, verdict table and record atomically. The driver (:mod:`labelgen.build`)
decides which scenes to label; this module only runs them.

A worker that dies (out-of-memory kill, segfault in an extension, ``os._exit`` in model code)
breaks the pool: every scene in flight at that moment is lost. Those scenes are then re-run one
at a time in a fresh pool, so a later death is attributed to exactly one scene; a scene that
kills its worker ``max_attempts`` times in isolation is failed (and recorded as failed), and the
other scenes finish. Ctrl-C in the driver stops the workers at once and re-raises; every scene
already written stays written, so a re-run resumes.
"""

from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, wait
from typing import Any

from labelgen import storage
from labelgen.manifests.store import write_failure
from labelgen.scene_task import BuildRequest, SceneJob, SceneResult, build_scene_task

__all__ = ["run_scenes_local", "DEFAULT_MAX_ATTEMPTS"]

DEFAULT_MAX_ATTEMPTS = 3


class _BarQueue:
    """In-process stand-in for the progress queue."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def run_scenes_local(
    req: BuildRequest, jobs: list[SceneJob], bar: Any, max_attempts: int = DEFAULT_MAX_ATTEMPTS
) -> list[SceneResult]:
    """Label ``jobs`` with ``req.workers`` processes (in-process for one worker or one scene)."""
    if req.workers <= 1 or len(jobs) <= 1:
        queue = _BarQueue(bar)
        return [build_scene_task(req, job, queue) for job in jobs]
    return _run_pool(req, jobs, bar, max_attempts)


def _is_worker_death(exc: BaseException) -> bool:
    from concurrent.futures.process import BrokenProcessPool

    from joblib.externals.loky.process_executor import TerminatedWorkerError

    return isinstance(exc, (TerminatedWorkerError, BrokenProcessPool))


def _run_pool(req: BuildRequest, jobs: list[SceneJob], bar: Any, max_attempts: int) -> list[SceneResult]:
    import multiprocessing

    from joblib.externals.loky import get_reusable_executor

    manager = multiprocessing.Manager()
    progress = manager.Queue()
    stop = threading.Event()

    def pump() -> None:
        while not stop.is_set() or not progress.empty():
            try:
                n = progress.get(timeout=0.1)
            except Exception:  # noqa: BLE001 - queue.Empty, or the manager is gone
                if stop.is_set():
                    return
                continue
            bar.update(n)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    workers = min(req.workers, len(jobs))
    fresh: deque[int] = deque(range(len(jobs)))  # never lost in a broken pool
    suspects: deque[int] = deque()  # in flight when a pool broke: re-run one at a time
    starts = [0] * len(jobs)
    deaths = [0] * len(jobs)
    results: dict[int, SceneResult] = {}
    executor = get_reusable_executor(max_workers=workers, reuse=False)
    running: dict[Future, int] = {}
    try:
        while fresh or suspects or running:
            isolating = bool(suspects)
            limit = 1 if isolating else workers
            while len(running) < limit and (suspects or (fresh and not isolating)):
                i = suspects.popleft() if suspects else fresh.popleft()
                starts[i] += 1
                running[executor.submit(build_scene_task, req, jobs[i], progress)] = i
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                i = running.pop(fut)
                exc = fut.exception()
                if exc is None:
                    res = fut.result()
                    res.attempts = starts[i]
                    results[i] = res
                elif _is_worker_death(exc):
                    broken = True
                    _lost(
                        i,
                        len(running) == 0 and isolating,
                        deaths,
                        suspects,
                        results,
                        jobs,
                        starts,
                        max_attempts,
                        exc,
                        req,
                    )
                else:  # a bug in the task itself: fail this scene, keep going
                    results[i] = _failed(jobs[i], f"{type(exc).__name__}: {exc}", starts[i], req)
            if broken:
                # Everything still in flight died with the pool: re-run those scenes in isolation.
                for fut, i in list(running.items()):
                    running.pop(fut)
                    suspects.append(i)
                executor = get_reusable_executor(max_workers=workers, reuse=False)
    except BaseException:
        # Ctrl-C (or anything else) in the driver: stop the workers now; written scenes stay.
        executor.shutdown(wait=False, kill_workers=True)
        raise
    finally:
        stop.set()
        thread.join(timeout=5)
        manager.shutdown()
    executor.shutdown(wait=True)
    return [results[i] for i in range(len(jobs))]


def _lost(
    i: int,
    attributed: bool,
    deaths: list[int],
    suspects: deque[int],
    results: dict[int, SceneResult],
    jobs: list[SceneJob],
    starts: list[int],
    max_attempts: int,
    exc: BaseException,
    req: BuildRequest,
) -> None:
    """A scene whose worker died: retried (in isolation) or, after ``max_attempts`` deaths alone, failed."""
    if attributed:
        deaths[i] += 1
    if deaths[i] >= max_attempts:
        msg = f"worker died {deaths[i]} times on this scene (last: {type(exc).__name__}: {_first_line(exc)})"
        results[i] = _failed(jobs[i], msg, starts[i], req)
    else:
        suspects.append(i)


def _failed(job: SceneJob, message: str, attempts: int, req: BuildRequest) -> SceneResult:
    try:
        write_failure(storage.location(req.out), job.scene.id, message, job.label_meta.get("label_sha256"))
    except OSError:
        pass
    return SceneResult(job.scene.id, "failed", message=message, attempts=attempts)


def _first_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0][:300] if lines else type(e).__name__
