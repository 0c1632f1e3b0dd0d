"""Subsampling of a scene's native frames to the label rate (``rate_hz``), shared by every adapter.

Public: :func:`select_by_rate`, :func:`native_period_us`, :func:`rate_option`, :func:`stride_option`,
:func:`check_exclusive`, :func:`keeps_all`,
:data:`DEFAULT_RATE_HZ`.

The rule (:func:`select_by_rate`), applied to the native frames of one scene in time order:
keep the first frame, then each frame whose timestamp is at least ``1 / rate_hz - period / 2``
after the last kept one, where ``period`` is the native frame period = the median difference of
consecutive native timestamps. So a 10 Hz scene keeps every 5th frame at 2 Hz (even with jitter),
2 Hz keyframes (nuScenes, OpenScene) are all kept, a 1 Hz scene keeps every frame, and a native
frame missing from the grid shifts the selection to the next frame instead of leaving a hole.
``rate_hz = 0`` (or ``inf``) keeps every native frame. The kept frames are numbered 0, 1, 2, ...
(``Frame.index``), consecutive.

Adapters with a ``stride`` option keep it for compatibility (every stride-th native frame, as
before): ``stride`` defaults to ``None`` (not given), and giving ``stride`` together with
``rate_hz`` is an error (:func:`check_exclusive`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from labelgen.adapters import DEFAULT_RATE_HZ, check_exclusive, option

__all__ = [
    "DEFAULT_RATE_HZ",
    "select_by_rate",
    "native_period_us",
    "rate_option",
    "stride_option",
    "check_exclusive",
    "keeps_all",
]


def rate_option(native: str = "") -> Any:
    """The ``rate_hz`` option field (one help text for every adapter)."""
    extra = f"; {native}" if native else ""
    return option(
        DEFAULT_RATE_HZ,
        "label rate in Hz: keep the first frame, then each frame at least 1/rate_hz - half the native frame period "
        f"after the last kept one (from timestamps); 0 or inf = every native frame{extra}",
        min=0.0,
    )


def stride_option(native: str) -> Any:
    """The legacy ``stride`` option field (``None`` = not given: ``rate_hz`` applies)."""
    return option(
        None,
        f"keep every stride-th native frame instead of using rate_hz ({native}); not together with rate_hz",
        min=1,
    )


def keeps_all(rate_hz: float) -> bool:
    """Whether ``rate_hz`` means "every native frame" (0 or inf)."""
    return rate_hz <= 0 or math.isinf(rate_hz)


def native_period_us(timestamps_us: Sequence[int] | np.ndarray) -> float:
    """Median difference of consecutive timestamps (0 for fewer than two frames)."""
    ts = np.asarray(timestamps_us, dtype=np.int64)
    if ts.size < 2:
        return 0.0
    return float(np.median(np.diff(ts)))


def select_by_rate(timestamps_us: Sequence[int] | np.ndarray, rate_hz: float) -> list[int]:
    """Positions (into ``timestamps_us``, which must be in time order) of the frames kept at ``rate_hz``.

    See the module docstring for the rule; ``rate_hz`` 0 or inf keeps every position."""
    ts = [int(t) for t in timestamps_us]
    if keeps_all(rate_hz) or len(ts) < 2:
        return list(range(len(ts)))
    min_gap_us = 1e6 / rate_hz - native_period_us(ts) / 2.0
    kept = [0]
    last = ts[0]
    for i in range(1, len(ts)):
        if ts[i] - last >= min_gap_us:
            kept.append(i)
            last = ts[i]
    return kept
