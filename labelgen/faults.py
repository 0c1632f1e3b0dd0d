"""Named fault points for crash testing (a leaf module).

Public: :func:`fault_point`, ``ENV``, ``POINTS``.

``LABELGEN_FAULT=POINT[:N]`` kills the process (SIGKILL: no cleanup, no ``finally``) the N-th time
(default 1st) that process reaches ``POINT``; ``LABELGEN_FAULT=POINT:N:exit`` calls ``os._exit(3)``
instead (what an out-of-memory kill or a crashing extension looks like to a pool). Unset, a fault
point costs one dictionary lookup. Tests use it to kill a build at exact places of the write path
and check that the resumed build is byte-identical to an uninterrupted one.
"""

from __future__ import annotations

import os
import signal

__all__ = ["fault_point", "ENV", "POINTS"]

ENV = "LABELGEN_FAULT"
POINTS = (
    "shard_temp",  # the shard's temporary file is open, nothing written yet
    "row_group",  # after a row group was written to the temporary
    "fsync",  # the temporary is complete, before its fsync
    "rename",  # fsynced, before the rename into place
    "verdicts_rename",  # a verdict table is complete, before its rename
    "record_rename",  # a scene record is complete, before its rename
    "manifest_temp",  # the manifest's temporary is written, before its fsync
    "manifest_rename",  # the manifest is complete, before its rename
)
_COUNTS: dict[str, int] = {}


def fault_point(name: str) -> None:
    """Kill this process here if ``LABELGEN_FAULT`` names ``name`` and its count is reached."""
    spec = os.environ.get(ENV)
    if not spec:
        return
    parts = spec.split(":")
    if parts[0] != name:
        return
    _COUNTS[name] = _COUNTS.get(name, 0) + 1
    target = int(parts[1]) if len(parts) > 1 and parts[1] else 1
    if _COUNTS[name] != target:
        return
    if len(parts) > 2 and parts[2] == "exit":
        os._exit(3)
    os.kill(os.getpid(), signal.SIGKILL)
