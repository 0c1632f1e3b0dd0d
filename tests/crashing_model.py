"""A ``python:`` depth model for fault tests: the synthetic world's ``sim`` model that misbehaves
on one image, as described by its ``--model-spec`` JSON file:

``{"on": IMAGE_PATH, "do": "exit" | "sys_exit" | "float16" | "int", "marker": FILE, "always": bool}``

* ``exit``: ``os._exit(1)`` -- the worker process dies with no exception and no cleanup; once
  (the marker file remembers it across processes) unless ``always``;
* ``sys_exit``: ``sys.exit(0)`` inside ``predict``;
* ``float16`` / ``int``: the output depth of that image has the wrong dtype.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np


class CrashingModel:
    def __init__(self, inner, spec: dict) -> None:
        self.inner, self.spec = inner, spec
        self.batch_size = 1
        self.identity = {"backend": "python", "name": "crashing-sim"}

    def predict(self, inputs):
        on, do = self.spec.get("on"), self.spec.get("do")
        hit = [inp.image_path == on for inp in inputs]
        if any(hit) and do in ("exit", "sys_exit"):
            marker = Path(self.spec["marker"])
            if self.spec.get("always") or not marker.exists():
                marker.write_text(str(os.getpid()))
                if do == "exit":
                    os._exit(1)
                sys.exit(0)
        outs = self.inner.predict(inputs)
        for h, out in zip(hit, outs):
            if h and do == "float16":
                out.depth = out.depth.astype(np.float16)
            elif h and do == "int":
                out.depth = out.depth.astype(np.int32)
        return outs


def make(dataset_root=None, model_spec=None, batch_size=None, device="auto") -> CrashingModel:
    from labelgen.depth.sim import SimModel

    spec = json.loads(Path(model_spec).read_text()) if model_spec else {}
    return CrashingModel(SimModel(dataset_root, batch_size=1), spec)
