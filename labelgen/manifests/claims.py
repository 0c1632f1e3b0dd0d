"""Scene claims: several jobs writing into one build folder without stepping on each other.

Public: :func:`claim`, :func:`release`, :func:`live_claim`, :func:`writer_id`, ``CLAIMS_DIR``.

A job that is about to label a scene creates ``OUT/claims/<name>.json`` (exclusive create: of two
jobs racing for a scene exactly one wins) holding its writer id (host, process, random), the
label hash and the start time; it removes the claim when the scene is written (or failed) and all
its claims when it ends. Another job that finds a *live* claim on a scene it would label either
skips the scene (same label hash: the other job is writing exactly what this one would) or is
refused (different label hash: the two would interleave different labels). A claim is not live
when it is older than ``STALE_CLAIM_AGE_S`` or, on this host only, when its process is gone: a
liveness test never crosses hosts.
"""

from __future__ import annotations

import json
import secrets
import time
from pathlib import Path
from typing import Any

from labelgen import storage
from labelgen.manifests.shards import _WRITER, _dead_local_writer, shard_name

__all__ = ["claim", "release", "release_all", "live_claim", "writer_id", "CLAIMS_DIR", "STALE_CLAIM_AGE_S"]

CLAIMS_DIR = "claims"
# A job labels one scene in minutes; a claim this old belongs to a job that died on another host.
STALE_CLAIM_AGE_S = 6 * 3600.0
_ID = f"{_WRITER}-{secrets.token_hex(4)}"


def writer_id() -> str:
    """This process's writer id: ``<host>-<pid>-<random>``."""
    return _ID


def _path(out: Path | str, scene: str) -> Path | str:
    return storage.join(storage.location(out), CLAIMS_DIR, f"{shard_name(scene)}.json")


def _read(path: Path | str) -> dict[str, Any] | None:
    try:
        data = json.loads(storage.read_bytes(path))
    except (FileNotFoundError, NotADirectoryError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def live_claim(out: Path | str, scene: str) -> dict[str, Any] | None:
    """The live claim of another writer on ``scene``, or ``None``."""
    path = _path(out, scene)
    data = _read(path)
    st = storage.stat(path) if data is not None else None
    if data is None or st is None or data.get("writer") == _ID:
        return None
    age = time.time() - (st.mtime_ns or 0) / 1e9
    writer = str(data.get("writer", ""))
    if age > STALE_CLAIM_AGE_S or _dead_local_writer(writer.rsplit("-", 1)[0]):
        return None
    return data


def claim(out: Path | str, scene: str, label_sha256: str) -> bool:
    """Claim ``scene`` for this writer; ``False`` if another live writer holds it. An exclusive
    create (``O_CREAT|O_EXCL``; a conditional PUT on an object store, see :mod:`labelgen.storage`)."""
    path = _path(out, scene)
    body = json.dumps({"scene": scene, "writer": _ID, "label_sha256": label_sha256, "since": time.time()}).encode()
    for _ in range(2):
        if storage.create_if_absent(path, body):
            return True
        if live_claim(out, scene) is not None:
            return False
        data = _read(path) or {}
        if data.get("writer") == _ID:
            return True
        storage.delete(path)  # a stale or dead writer's claim
    return False


def release(out: Path | str, scene: str) -> None:
    """Remove this writer's claim on ``scene`` (another writer's claim is left alone)."""
    path = _path(out, scene)
    data = _read(path)
    if data is not None and data.get("writer") == _ID:
        storage.delete(path)


def release_all(out: Path | str) -> None:
    folder = storage.join(storage.location(out), CLAIMS_DIR)
    for name in storage.list_names(folder, ".json"):
        path = storage.join(folder, name)
        data = _read(path)
        if data is not None and data.get("writer") == _ID:
            storage.delete(path)
