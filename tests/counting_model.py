"""A ``python:`` depth model for tests that counts every load and predict call.

``python:counting_model:make`` wraps the synthetic world's ``sim`` model. ``make.identity`` gives
the model's identity without loading it (what labelgen's label hash uses), so a build that only
re-judges never calls ``make``. Counts go to ``CALLS`` (in-process builds) and, when the
environment variable ``COUNTING_MODEL_LOG`` names a file, one line per event to that file (builds
in worker processes).
"""

from __future__ import annotations

import os
from typing import Any

CALLS = {"load": 0, "predict": 0}


def _log(event: str) -> None:
    CALLS[event] += 1
    path = os.environ.get("COUNTING_MODEL_LOG")
    if path:
        with open(path, "a") as fh:
            fh.write(event + "\n")


class CountingModel:
    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.batch_size = inner.batch_size
        self.identity = {"backend": "python", "name": "counting-sim", **identity()}

    def predict(self, inputs):
        _log("predict")
        return self.inner.predict(inputs)


def identity(**_: Any) -> dict:
    return {"backend": "python", "name": "counting-sim", "version": 1}


def make(dataset_root=None, model_spec=None, batch_size=None, device="auto") -> CountingModel:
    from labelgen.depth.sim import SimModel

    _log("load")
    return CountingModel(SimModel(dataset_root))


make.identity = identity
