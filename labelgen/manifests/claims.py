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
import os
import secrets
import time
from pathlib import Path
from typing import Any

from labelgen.manifests.shards import _WRITER, _dead_local_writer, shard_name

__all__ = ["claim", "release", "release_all", "live_claim", "writer_id", "CLAIMS_DIR", "STALE_CLAIM_AGE_S"]

CLAIMS_DIR = "claims"
# A job labels one scene in minutes; a claim this old belongs to a job that died on another host.
STALE_CLAIM_AGE_S = 6 * 3600.0
_ID = f"{_WRITER}-{secrets.token_hex(4)}"


def writer_id() -> str:
    """This process's writer id: ``<host>-<pid>-<random>``."""
    return _ID


def _path(out: Path, scene: str) -> Path:
    return Path(out) / CLAIMS_DIR / f"{shard_name(scene)}.json"


def live_claim(out: Path, scene: str) -> dict[str, Any] | None:
    """The live claim of another writer on ``scene``, or ``None``."""
    path = _path(out, scene)
    try:
        data = json.loads(path.read_text())
        age = time.time() - path.stat().st_mtime
    except (FileNotFoundError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("writer") == _ID:
        return None
    writer = str(data.get("writer", ""))
    if age > STALE_CLAIM_AGE_S or _dead_local_writer(writer.rsplit("-", 1)[0]):
        return None
    return data


def claim(out: Path, scene: str, label_sha256: str) -> bool:
    """Claim ``scene`` for this writer; ``False`` if another live writer holds it."""
    path = _path(out, scene)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = json.dumps({"scene": scene, "writer": _ID, "label_sha256": label_sha256, "since": time.time()}).encode()
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if live_claim(out, scene) is not None:
                return False
            try:
                data = json.loads(path.read_text())
            except (FileNotFoundError, ValueError):
                data = {}
            if data.get("writer") == _ID:
                return True
            path.unlink(missing_ok=True)  # a stale or dead writer's claim
            continue
        with os.fdopen(fd, "wb") as fh:
            fh.write(body)
        return True
    return False


def release(out: Path, scene: str) -> None:
    """Remove this writer's claim on ``scene`` (another writer's claim is left alone)."""
    path = _path(out, scene)
    try:
        data = json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return
    if data.get("writer") == _ID:
        path.unlink(missing_ok=True)


def release_all(out: Path) -> None:
    folder = Path(out) / CLAIMS_DIR
    if not folder.is_dir():
        return
    for path in folder.glob("*.json"):
        try:
            if json.loads(path.read_text()).get("writer") == _ID:
                path.unlink(missing_ok=True)
        except (FileNotFoundError, ValueError):
            continue
