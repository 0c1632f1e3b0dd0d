"""The ``sim`` depth backend: a simulated monocular model for worlds written by labelgen.synthetic.

Public: :class:`SimModel`, :func:`affine_params`.

For an image ``truth/<image stem>.npz`` holds the exact z-depth ``D``. The sim model returns

    d_model = (D_seen - t) / s * (1 + n(x, y)),   mask = D > 0 (sky is invalid),

with an unknown per-image affine (s in [0.8, 1.2], t in [-1, 1] m, drawn deterministically from a
hash of (seed, image_path), near metric as real models are, so clean images pass DVGT's scale and
shift bounds) and a smooth multiplicative noise field n of about 1 %. ``D_seen`` is the scene as
the model perceives it: the truth ``D`` for clean images; for images listed in
``truth/injections.json`` the model side of their failure pattern, written by the generator
(:mod:`labelgen.synthetic.inject`) into the truth file:

* (a) the injected trailer's pixels (``inject_mask``) are masked as if they were sky (overlap drops);
* (b), (c), (d) on ``inject_mask`` the model perceives ``inject_depth`` instead of ``D``: noise
  patches on the badly exposed image (b, whose fully clipped pixels in ``inject_invalid`` the model
  also masks), false relief on the billboard (c), depth smeared along
  the blur direction with wrong streaks (d). These errors have no scale/shift component of their
  own (see :func:`labelgen.synthetic.inject.wrong_depth`), so a correct alignment still finds the
  model's affine and the error shows in AbsRel / delta1, as a real model's structural error does;
* ``collapse``: on ``inject_mask`` (a patch holding 3-8 % of the LiDAR pixels) the model perceives a
  far depth ``inject_depth`` (300-1500 m) and keeps it valid: grossly wrong leverage points that
  collapse plain ROE (scale ~0.01, a flat label).

The ego body (``ego_body`` records, :mod:`labelgen.synthetic.egobody`) needs nothing here: the
model sees the body and returns its true depth, as a real model does, while the LiDAR paints the
ground behind it onto the body.

Everything is deterministic for a given seed and image path. The sim model works only on roots
written by the synthetic generator; it is never a fallback for real data.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from labelgen.depth.base import DepthInput, DepthModelError, DepthOutput, predict_checked

__all__ = ["SimModel", "affine_params"]

SCALE_RANGE = (0.8, 1.2)
SHIFT_RANGE_M = (-1.0, 1.0)
NOISE_REL = 0.01


def _rng(seed: int, image_path: str, purpose: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}\0{image_path}\0{purpose}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def affine_params(seed: int, image_path: str, min_true_depth_m: float) -> tuple[float, float]:
    """The (s, t) of an image: ``d_model = (d_true - t) / s`` before noise. ``t`` is capped at half
    the nearest true depth so that every valid model depth stays positive."""
    r = _rng(seed, image_path, "affine")
    s = float(r.uniform(*SCALE_RANGE))
    t = float(r.uniform(*SHIFT_RANGE_M))
    return s, min(t, 0.5 * float(min_true_depth_m))


def _smooth_field(r: np.random.Generator, height: int, width: int, cells: tuple[int, int], sigma: float) -> np.ndarray:
    """A smooth random field (bicubic upsampling of a coarse Gaussian grid)."""
    coarse = r.normal(0.0, sigma, cells).astype(np.float32)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)


class SimModel:
    """Simulated depth model over a synthetic world root (``dataset_root`` = ``OUT/world``)."""

    def __init__(self, dataset_root: str | Path, seed: int = 0, batch_size: int = 8) -> None:
        self.root = Path(dataset_root)
        self.seed = int(seed)
        self.batch_size = int(batch_size)
        self.identity = {"backend": "sim", "file": None, "sha256": None, "seed": self.seed}
        self.truth_dir = self.root / "truth"
        if not self.truth_dir.is_dir():
            raise DepthModelError(
                f"{self.truth_dir}: no truth folder. The sim depth model works only on dataset roots written by the "
                "synthetic generator (labelgen.synthetic.generate_world / `labelgen demo`); use a real model backend "
                "(onnx, torchscript, moge) for real data"
            )
        inj_path = self.truth_dir / "injections.json"
        self.injections: dict[str, dict] = {}
        if inj_path.is_file():
            try:
                records = json.loads(inj_path.read_text())
            except json.JSONDecodeError as e:
                raise DepthModelError(f"{inj_path}: not valid JSON ({e}); regenerate the synthetic world") from e
            self.injections = {r["image_path"]: r for r in records}

    def predict(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]:
        """One output per input, in order; a missing or mismatched truth file gives a
        :class:`DepthModelError` item naming the file (through
        :func:`~labelgen.depth.base.predict_checked`, as every backend)."""
        return predict_checked(self, inputs)

    def predict_batch(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]:
        """The raw batch call: each input on its own (the simulation has no batch dimension)."""
        out: list[DepthOutput | DepthModelError] = []
        for item in inputs:
            try:
                out.append(self._predict_one(item))
            except DepthModelError as e:
                out.append(e)
        return out

    def _truth(self, image_path: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        path = self.truth_dir / f"{Path(image_path).name.rsplit('.', 1)[0]}.npz"
        if not path.is_file():
            raise DepthModelError(
                f"{path}: no truth depth for image {image_path}. The sim depth model works only on images written by "
                "the synthetic generator; regenerate the world or use a real model backend"
            )
        with np.load(path, allow_pickle=False) as z:
            depth = np.asarray(z["depth"], dtype=np.float32)
            mask = np.asarray(z["inject_mask"], dtype=bool) if "inject_mask" in z.files else None
            seen = np.asarray(z["inject_depth"], dtype=np.float32) if "inject_depth" in z.files else None
            invalid = np.asarray(z["inject_invalid"], dtype=bool) if "inject_invalid" in z.files else None
        return depth, mask, seen, invalid

    def _predict_one(self, item: DepthInput) -> DepthOutput:
        truth, inject_mask, inject_depth, inject_invalid = self._truth(item.image_path)
        h, w = truth.shape
        if item.image.shape[:2] != (h, w):
            raise DepthModelError(
                f"{item.image_path}: image is {item.image.shape[1]}x{item.image.shape[0]} but its truth depth is "
                f"{w}x{h}; the image does not belong to this synthetic world"
            )
        valid = truth > 0
        seen = truth
        mask = valid.copy()
        rec = self.injections.get(item.image_path)
        pat = rec.get("pattern") if rec is not None else None
        if pat == "a" and inject_mask is not None:
            mask &= ~inject_mask
        elif pat in ("b", "c", "d", "collapse"):
            if inject_mask is None or inject_depth is None:
                raise DepthModelError(
                    f"{self.truth_dir}: the truth file of {item.image_path} (pattern {pat}) has no inject_mask / "
                    "inject_depth; the world was written by an older generator, regenerate it"
                )
            seen = np.where(inject_mask & valid, inject_depth, truth).astype(np.float32)
            if inject_invalid is not None:
                mask &= ~inject_invalid
        # t is capped by the nearest perceived depth so that every valid model depth stays positive.
        min_seen = float(seen[valid].min()) if valid.any() else 1.0
        s, t = affine_params(self.seed, item.image_path, min_seen)
        noise = _smooth_field(_rng(self.seed, item.image_path, "noise"), h, w, (4, 7), NOISE_REL)
        depth = np.where(mask, (seen - t) / s * (1.0 + noise), 0.0).astype(np.float32)
        return DepthOutput(depth=depth, mask=mask)
