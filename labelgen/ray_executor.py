"""``--executor ray``: scenes spread over a Ray cluster, one loaded depth model per actor.

Public: :func:`run_scenes_ray`, :func:`retryable_errors`, :class:`RayExecutorError`.

Install with the ``ray`` extra (``pip install 'labelgen[ray]'``). The driver is
:func:`labelgen.build.run_build`: it selects scenes, skips current shards (so a killed driver resumes on rerun) and writes the manifest;
this module only labels the scenes still to do.

Design:

- A pool of ``SceneWorker`` actors, each holding one adapter and one depth model (loaded once, in
  ``warmup``), with ``num_gpus=1`` when the cluster has GPUs and ``num_cpus=1`` otherwise. An actor
  labels a whole scene with :func:`labelgen.scene_task.build_scene_task`, so its shard is written to
  the shared output folder atomically, exactly as by the local executor (same rows, same bytes of
  content): a Ray build and a local build of the same input give identical shards.
- One scene in flight per actor; the driver hands the next scene to whichever actor finishes.
- Actor or node death (``RayActorError`` and friends): the dead actor is replaced and the scene is
  retried on the new actor, at most ``max_attempts`` times in all. If the dead actor had already
  renamed the shard into place (death between the rename and the reply), the shard is current and
  is taken as built instead of being written again; the dead actor's half-written temporary is
  removed. The scene's :class:`SceneResult` carries ``attempts`` > 1 so the summary and the
  manifest (``retried_scenes``) report it.
- Progress: actors send per-image counts to a small progress actor (fire and forget); the driver
  drains it into the tqdm bar while it waits for scenes.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from labelgen import storage
from labelgen.errors import LabelgenError
from labelgen.manifests.store import file_matches, read_record
from labelgen.scene_task import BuildRequest, SceneJob, SceneResult, build_scene_task

__all__ = ["run_scenes_ray", "retryable_errors", "RayExecutorError"]

log = logging.getLogger(__name__)

DEFAULT_MAX_ATTEMPTS = 3
_POLL_S = 0.25


class RayExecutorError(LabelgenError, RuntimeError):
    """Ray is not installed, or the cluster cannot run the build (a worker cannot open the dataset
    or the model at the paths the driver sees); the message says what to install or make reachable."""


def retryable_errors() -> tuple[type[BaseException], ...]:
    """Ray errors meaning "the process or node running the scene is gone" (worth retrying elsewhere)."""
    import ray.exceptions as rex

    names = (
        "RayActorError",
        "ActorDiedError",
        "ActorUnavailableError",
        "WorkerCrashedError",
        "NodeDiedError",
        "ObjectLostError",
        "OwnerDiedError",
        "LocalRayletDiedError",
    )
    return tuple(getattr(rex, n) for n in names if isinstance(getattr(rex, n, None), type))


class _ProgressSink:
    """What build_scene_task sees as its progress queue inside an actor: ``put(n)`` forwards to the
    progress actor without waiting (a lost count only makes the bar lag; rows are counted exactly)."""

    def __init__(self, actor: Any) -> None:
        self.actor = actor

    def put(self, n: int) -> None:
        self.actor.add.remote(int(n))


def _define_actors():
    import ray

    @ray.remote(num_cpus=0)
    class ProgressActor:
        def __init__(self) -> None:
            self.pending = 0

        def add(self, n: int) -> None:
            self.pending += n

        def drain(self) -> int:
            n, self.pending = self.pending, 0
            return n

    @ray.remote
    class SceneWorker:
        """Holds one adapter and one depth model for its whole life; labels whole scenes."""

        def __init__(self, req: BuildRequest) -> None:
            self.req = req

        def warmup(self) -> dict:
            import os
            import socket

            from labelgen.scene_task import open_adapter, open_model

            open_adapter(self.req)
            model = open_model(self.req)
            return {"pid": os.getpid(), "host": socket.gethostname(), "model": model.identity}

        def build(self, job: SceneJob, progress: Any) -> SceneResult:
            return build_scene_task(self.req, job, _ProgressSink(progress))

    return ProgressActor, SceneWorker


def run_scenes_ray(
    req: BuildRequest,
    todo: list[SceneJob],
    bar: Any = None,
    address: str | None = None,
    num_actors: int | None = None,
    max_attempts: int = DEFAULT_MAX_ATTEMPTS,
    gpus_per_actor: float | None = None,
    cpus_per_actor: float | None = None,
) -> list[SceneResult]:
    """Label ``todo`` on Ray; returns one SceneResult per scene, in ``todo`` order.

    ``address``: an existing cluster ("auto", "ray://host:10001", "host:6379"); None uses the
    already initialised Ray session, else ``RAY_ADDRESS``, else starts a local one (shut down at the
    end). ``num_actors``: default one per GPU in the cluster, or (CPU only) CPUs - 1 so Ray's own
    tasks keep a CPU; never more than there are scenes. ``max_attempts``: runs of one scene in all
    (first run + retries after actor death).
    """
    try:
        import ray
    except ImportError as e:
        raise RayExecutorError(
            "--executor ray needs Ray: pip install 'labelgen[ray]' (or pip install 'ray>=2.9')"
        ) from e
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
    if not todo:
        return []

    started_here = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"logging_level": logging.WARNING}
        if address is None:
            kwargs["include_dashboard"] = False
        ray.init(address=address, **kwargs)
        started_here = True
    try:
        return _run(ray, req, todo, bar, num_actors, max_attempts, gpus_per_actor, cpus_per_actor)
    finally:
        if started_here:
            ray.shutdown()


def _run(ray, req, todo, bar, num_actors, max_attempts, gpus_per_actor, cpus_per_actor) -> list[SceneResult]:
    ProgressActor, SceneWorker = _define_actors()
    resources = ray.cluster_resources()
    cluster_gpus = int(resources.get("GPU", 0))
    cluster_cpus = int(resources.get("CPU", 1))
    if gpus_per_actor is None:
        gpus_per_actor = 1 if cluster_gpus >= 1 else 0
    if cpus_per_actor is None:
        cpus_per_actor = 1
    if num_actors is None:
        num_actors = cluster_gpus if gpus_per_actor else max(1, cluster_cpus - 1)
    num_actors = max(1, min(int(num_actors), len(todo)))
    options = {"num_cpus": cpus_per_actor, "num_gpus": gpus_per_actor}
    log.info("ray: %d actors (%s) for %d scenes", num_actors, options, len(todo))

    progress = ProgressActor.remote()
    retryable = retryable_errors()
    out = storage.location(req.out)  # a folder or an s3:// URI

    def new_actor():
        actor = SceneWorker.options(**options).remote(req)
        return actor, actor.warmup.remote()

    # Start the pool and wait until every actor holds its model: a model that cannot load on the
    # workers (missing file on that node, missing package) is a configuration error, reported once.
    started = [new_actor() for _ in range(num_actors)]  # all load their models in parallel
    actors: list[Any] = [a for a, _ in started]
    info: dict[int, dict] = {}
    for slot, (_, ready) in enumerate(started):
        try:
            info[slot] = ray.get(ready)
        except Exception as e:  # noqa: BLE001 - re-raised with what to fix
            raise RayExecutorError(
                f"ray: a SceneWorker could not open the adapter/model on its node ({type(e).__name__}: "
                f"{_first_line(e)}); the dataset root {req.root} and the model {req.model} must be reachable at the "
                "same paths on every node, with labelgen and its model packages installed"
            ) from e

    queue = list(range(len(todo)))[::-1]  # pop() from the end = todo order
    attempts = [0] * len(todo)
    results: list[SceneResult | None] = [None] * len(todo)
    running: dict[Any, tuple[int, int]] = {}  # object ref -> (scene index, actor slot)

    def submit(slot: int) -> None:
        i = queue.pop()
        attempts[i] += 1
        ref = actors[slot].build.remote(todo[i], progress)
        running[ref] = (i, slot)

    for slot in range(num_actors):
        if queue:
            submit(slot)

    while running:
        done, _ = ray.wait(list(running), num_returns=1, timeout=_POLL_S)
        _drain(ray, progress, bar)
        for ref in done:
            i, slot = running.pop(ref)
            scene = todo[i].scene
            try:
                res = ray.get(ref)
                res.attempts = attempts[i]
                results[i] = res
            except retryable as e:
                dead_pid = info.get(slot, {}).get("pid")
                log.warning("ray: actor died on scene %s (attempt %d): %s", scene.id, attempts[i], _first_line(e))
                _remove_temporaries(out, dead_pid, info.get(slot, {}).get("host"))
                # Replace the dead actor before anything else so the pool keeps its size.
                try:
                    ray.kill(actors[slot], no_restart=True)
                except Exception:  # noqa: BLE001 - it is dead already
                    pass
                actors[slot], ready = new_actor()
                try:
                    info[slot] = ray.get(ready)
                except Exception as e2:  # noqa: BLE001 - a node that cannot even start an actor
                    info.pop(slot, None)
                    log.warning("ray: replacement actor failed to start: %s", _first_line(e2))
                rec = read_record(out, scene.id)
                if _is_done(out, rec, todo[i].label_meta.get("label_sha256")):
                    # The dead actor wrote the scene's record before dying: keep it, do not write it twice.
                    results[i] = SceneResult(scene.id, "built", rows=rec["shard"]["rows"], attempts=attempts[i])
                elif attempts[i] < max_attempts:
                    queue.append(i)  # retried next, on the fresh actor
                else:
                    results[i] = SceneResult(
                        scene.id,
                        "failed",
                        message=f"worker died {attempts[i]} times on this scene (last: {type(e).__name__}: {_first_line(e)})",
                        attempts=attempts[i],
                    )
            except Exception as e:  # noqa: BLE001 - any other Ray error fails this scene only
                results[i] = SceneResult(
                    scene.id, "failed", message=f"{type(e).__name__}: {_first_line(e)}", attempts=attempts[i]
                )
            if queue and slot in info:
                submit(slot)
        if queue and not running:
            # Every actor failed to restart: try once more to get a slot, else give up on the rest.
            slot = 0
            actors[slot], ready = new_actor()
            try:
                info[slot] = ray.get(ready)
                submit(slot)
            except Exception as e:  # noqa: BLE001
                for i in queue:
                    results[i] = SceneResult(
                        todo[i].scene.id, "failed", message=f"no Ray worker available: {_first_line(e)}"
                    )
                queue.clear()
    time.sleep(0.05)  # let the last fire-and-forget progress counts land
    _drain(ray, progress, bar)
    for actor in actors:
        try:
            ray.kill(actor, no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass
    ray.kill(progress, no_restart=True)
    return [r for r in results if r is not None]


def _drain(ray, progress, bar) -> None:
    n = ray.get(progress.drain.remote())
    if n and bar is not None:
        bar.update(n)


def _is_done(out: Path | str, rec: dict | None, label_sha: str | None) -> bool:
    return bool(
        rec
        and rec.get("status") == "built"
        and rec.get("label_sha256") == label_sha
        and file_matches(out, rec.get("shard"))
        and file_matches(out, rec.get("verdicts"))
    )


def _remove_temporaries(out: Path | str, pid: int | None, host: str | None) -> None:
    """Delete the half-written temporaries a dead actor left (temporaries are named by host and pid)."""
    import re

    if pid is None or not isinstance(out, Path):  # an object store holds no temporaries (staging is node-local)
        return
    writer = f"{re.sub(r'[^A-Za-z0-9-]', '-', host or '')[:32]}-{pid}-"
    for sub in ("shards", "verdicts", "records"):
        for tmp in (out / sub).glob(f".*.tmp-{writer}*"):
            tmp.unlink(missing_ok=True)


def _first_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0][:300] if lines else type(e).__name__
