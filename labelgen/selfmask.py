"""Self-occlusion masks: where a camera sees its own vehicle's body, so that no label is made there.

Public: :class:`SelfMask`, :class:`SelfMaskParams`, :data:`SOURCES`, :data:`MODES`,
:func:`compute_scene_masks`, :func:`masks_from_images`, :func:`sample_frames`, :func:`load_mask_file`,
:func:`file_masks`, :class:`KnownBody`, :func:`geometry_masks`, :func:`synthetic_ego_body`, :func:`resolve_mode`,
:func:`scene_masks`, :class:`SceneMaskCache`, :func:`apply_to_sparse`, :func:`apply_to_dense`.

Some rigs see their own body: DDAD's cameras see the bonnet and the wings at the image bottom. The
LiDAR, mounted higher, sees the ground behind that part of the body, so projected LiDAR paints ground
depth onto the body and a dense label covers it. A :class:`SelfMask` per camera (bool ``(H, W)``,
``True`` = body) removes both: :func:`apply_to_sparse` drops the LiDAR pixels inside,
:func:`apply_to_dense` zeroes a dense label there. Its ``source`` says where it came from:

* ``"data"`` (:func:`compute_scene_masks`): from the scene's own images. The body moves with the
  camera, the world does not: over frames spread across a scene the body's pixels keep their values
  while the scene behind changes. At a working width of ~240 px (1/8 of DDAD's 1936) and on up to 8
  frames (less those with a frame-wide defect, blurred or clipped), a pixel is *static* when no
  frame (but one in three: a glare, a drop on the lens) departs from the per-pixel median by more
  than ``max(static_abs, static_rel * value)`` in luma and ``chroma_tol`` in chroma (the values
  themselves, after a per-frame gain for auto exposure, not only their gradients). Sky and
  featureless road are static too, so a static region is kept only if it is a connected component
  that touches the bottom border or a side border in the lower half of the image but not the top
  border (sky does; a vehicle that drives alongside at the same speed is static too, and is seen
  higher up), and holds *evidence*: enough pixels with texture (gradient magnitude of the median
  image >= ``texture_min``) whose whole 3x3 support is static (a featureless region cannot prove
  that it does not move). The kept components are closed, hole-filled, grown by ``margin_px``
  working pixels and upsampled to the camera's size (and grown by ``full_margin_px``). Refusals are
  explicit (``source = "none"`` with a ``reason``): fewer than ``min_frames`` readable frames; a
  scene that barely moves (less than ``min_motion_share`` of the image changes by ``change_level``
  grey levels: a parked vehicle, where the body cannot be told from the world); a static region
  larger than ``max_area_share`` of the image.
* ``"file"`` (:func:`file_masks`): supplied PNGs, ``<dir>/<scene>/<camera>.png`` or
  ``<dir>/<camera>.png``, non-zero = body, resized (nearest) to the camera's size.
* ``"geometry"`` (:func:`geometry_masks`): a known body (:class:`KnownBody`): per camera, the mask
  rendered from a body model through that camera's calibration. The synthetic world renders its ego
  body (``labelgen.synthetic.egobody``) and stores the masks as
  ``truth/egomask_<scene>_<camera>.png`` (:func:`synthetic_ego_body` finds them); this module reads
  masks and never imports the synthetic package (it is a lower layer).
* ``"none"``: no mask (an all-False array), with the reason.

:func:`scene_masks` picks the source by ``mode`` (:data:`MODES`, :func:`resolve_mode`: ``auto`` =
a supplied file, else a known body model, else the data method where the dataset needs it (DDAD),
else nothing) and caches per scene and camera (:class:`SceneMaskCache`: in memory, and on disk
under ``LABELGEN_CACHE_DIR/selfmask`` when that variable is set). Cost (``bench/selfmask.py``): JPEGs
are decoded at 1/2-1/8 size by libjpeg's DCT scaling, so a DDAD camera (8 frames of 1936x1216) costs
a few tens of ms per scene, well under 1 ms per labelled image.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labelgen.geometry import SparseDepth
from labelgen.types import Camera, Frame

__all__ = [
    "SelfMask",
    "SelfMaskParams",
    "SOURCES",
    "MODES",
    "compute_scene_masks",
    "masks_from_images",
    "sample_frames",
    "load_mask_file",
    "file_masks",
    "KnownBody",
    "geometry_masks",
    "synthetic_ego_body",
    "resolve_mode",
    "scene_masks",
    "SceneMaskCache",
    "apply_to_sparse",
    "apply_to_dense",
]

SOURCES = ("data", "file", "geometry", "none")
MODES = ("auto", "data", "file", "geometry", "off")
# Datasets whose cameras see the ego body, where ``auto`` runs the data method.
DATA_BY_DEFAULT = ("ddad",)


@dataclass(frozen=True)
class SelfMaskParams:
    """Parameters of the data method (:func:`masks_from_images`); grey levels are 0-255 at the
    working resolution (``work_width`` px wide, frames averaged down, so sensor noise is small).

    max_frames / min_frames: frames sampled per camera of a scene (spread over it) / needed.
    static_abs, static_rel, chroma_tol: a pixel is static when every frame (but one in three) stays
        within ``max(static_abs, static_rel * median luma)`` of the per-pixel median luma (YCrCb) and
        within ``chroma_tol`` of its median chroma.
    change_level, min_motion_share: the scene moves when at least ``min_motion_share`` of the image
        departs by more than ``change_level`` in some frame.
    texture_min: gradient magnitude (Sobel, grey levels per working pixel) of an evidence pixel.
    min_evidence_share, min_evidence_px: evidence needed in a kept component (share of its area, and
        at least this many pixels).
    min_area_share, max_area_share: a kept component's size limits; a union above the maximum means
        the scene did not move enough (no mask).
    margin_px, full_margin_px: working pixels the mask grows by (its outline is blurred by the
        downsampling and by JPEG's 8x8 blocks), then full-resolution pixels after upsampling.
    """

    max_frames: int = 8
    min_frames: int = 3
    work_width: int = 240
    static_abs: float = 2.5
    static_rel: float = 0.03
    chroma_tol: float = 12.0
    change_level: float = 20.0
    min_motion_share: float = 0.2
    texture_min: float = 8.0
    min_evidence_share: float = 0.02
    min_evidence_px: int = 6
    min_area_share: float = 0.002
    max_area_share: float = 0.6
    margin_px: int = 2
    full_margin_px: int = 2

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SelfMask:
    """The ego-body region of one camera: ``mask`` bool (H, W), ``True`` = body; ``source`` one of
    :data:`SOURCES`; ``reason``: how it was made or why there is none; ``stats``: numbers behind it
    (frames used, motion share, working size, ...)."""

    camera: str
    mask: np.ndarray
    source: str
    reason: str = ""
    stats: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"SelfMask.source must be one of {SOURCES}, got {self.source!r}")
        m = np.asarray(self.mask)
        if m.ndim != 2 or m.dtype != bool:
            raise ValueError(f"SelfMask.mask must be a bool (H, W) array, got {m.dtype} {m.shape}")

    @classmethod
    def none(cls, camera: str, width: int, height: int, reason: str, **stats: Any) -> SelfMask:
        return cls(camera, np.zeros((int(height), int(width)), bool), "none", reason, stats)

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape

    @property
    def share(self) -> float:
        """Share of the image inside the mask."""
        return float(self.mask.mean()) if self.mask.size else 0.0

    @property
    def empty(self) -> bool:
        return not bool(self.mask.any())


# --- the data method ------------------------------------------------------------------------------


def sample_frames(frames: Sequence[Frame], max_frames: int = 8) -> list[Frame]:
    """Up to ``max_frames`` frames spread evenly over ``frames`` (first and last included)."""
    frames = list(frames)
    if len(frames) <= max_frames:
        return frames
    idx = np.unique(np.round(np.linspace(0, len(frames) - 1, max_frames)).astype(int))
    return [frames[i] for i in idx]


def _reduction(width: int, work_width: int) -> int:
    """The largest libjpeg DCT scale 1/r (r in 1, 2, 4, 8) that keeps the image >= work_width wide."""
    for r in (8, 4, 2):
        if width / r >= work_width:
            return r
    return 1


_REDUCED = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


def _decode_small(camera: Camera, work_width: int) -> np.ndarray:
    """The camera's image decoded at 1/r size (BGR uint8); raises with the image path if unreadable."""
    data = camera.read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[_reduction(camera.width, work_width)]) if data else None
    if img is None:
        raise ValueError(f"{camera.image_path}: image is empty or corrupt (cannot be decoded)")
    return img


def _work_size(width: int, height: int, work_width: int) -> tuple[int, int]:
    """Frames up to 1.5x the working width are used as they are (a reduced JPEG decode lands there)."""
    if width <= 1.5 * work_width:
        return int(width), int(height)
    return int(work_width), max(1, int(round(height * work_width / width)))


def masks_from_images(
    images: Sequence[np.ndarray], params: SelfMaskParams = SelfMaskParams()
) -> tuple[np.ndarray | None, str, dict[str, Any]]:
    """The data method on one camera's frames (same size, (H, W, 3) uint8, any channel order).

    Returns ``(mask, reason, stats)`` at the working resolution (``stats["work_size"]`` = (w, h)):
    ``mask`` is a bool array, or ``None`` with the reason when the frames cannot tell the body from
    the world (see the module docstring).
    """
    n = len(images)
    stats: dict[str, Any] = {"frames": n}
    if n < params.min_frames:
        return None, f"{n} readable frame(s); the data method needs at least {params.min_frames}", stats
    h0, w0 = images[0].shape[:2]
    if any(im.shape[:2] != (h0, w0) for im in images):
        raise ValueError("masks_from_images: the frames of one camera differ in size")
    w, h = _work_size(w0, h0, params.work_width)
    stats["work_size"] = (w, h)
    small = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) if (w, h) != (w0, h0) else im for im in images]
    small, dropped = _usable_frames(small, params.min_frames)
    stats["dropped_frames"] = dropped
    n = len(small)
    stats["used_frames"] = n
    # Luma and chroma apart: JPEG stores chroma at half resolution and quantises it coarsely, so a
    # moving, strongly coloured edge (a yellow lane line) next to the body shifts the body's chroma by
    # several levels over a whole block; chroma only has to rule out gross colour changes.
    # Frames on the last (contiguous) axis: medians and order statistics over a handful of values per
    # pixel run several times faster that way than across (N, H, W) planes.
    ycc = np.stack([cv2.cvtColor(im, cv2.COLOR_BGR2YCrCb) for im in small], axis=-1)  # (h, w, 3, N)
    raw_luma = ycc[:, :, 0].astype(np.float32)  # (h, w, N)
    chroma = ycc[:, :, 1:].astype(np.int16)
    dev_chroma = np.abs(chroma - _median_last(chroma).astype(np.int16)[..., None]).max(axis=2)
    dev_chroma = dev_chroma.astype(np.float32)
    # Auto exposure scales the body's values with the scene: one gain per frame (on luma), the median
    # ratio over the pixels that are static up to a loose tolerance (within 20 % in every frame).
    # Two passes (the second on the pixels that the first gains make static within three times the
    # tolerance); the gains are kept only if they make more textured pixels static than no gains do
    # (a featureless sky whose brightness drifts must not impose its drift on the body).
    med = _median_last(raw_luma)
    tol = np.maximum(params.static_abs, params.static_rel * med)
    dev = np.abs(raw_luma - med[..., None])
    plain = (med, tol, dev)
    loose = (dev <= np.maximum(3.0 * tol, 0.2 * med)[..., None]).all(axis=-1) & (med > 10.0)
    gains = np.ones(n, np.float32)
    for _ in range(2):
        if loose.sum() < 50:
            break
        ratios = np.ascontiguousarray((med[loose][:, None] / np.maximum(raw_luma[loose], 1e-3)).T)  # (N, pixels)
        gains = np.clip(np.median(ratios, axis=1), 0.5, 2.0).astype(np.float32)
        luma = raw_luma * gains
        med = _median_last(luma)
        tol = np.maximum(params.static_abs, params.static_rel * med)
        dev = np.abs(luma - med[..., None])
        loose = (dev <= 3.0 * tol[..., None]).all(axis=-1) & (med > 10.0)
    if not np.all(gains == 1.0):
        k_static = n - 1 - (n - 1) // 3
        textured = _gradient(plain[0]) >= params.texture_min
        with_gain = int(((np.sort(dev, axis=-1)[..., k_static] <= tol) & textured).sum())
        without = int(((np.sort(plain[2], axis=-1)[..., k_static] <= plain[1]) & textured).sum())
        if with_gain <= without:
            gains = np.ones(n, np.float32)
            med, tol, dev = plain
    stats["gains"] = [round(float(g), 4) for g in gains]
    dev_max = np.maximum(dev, dev_chroma).max(axis=-1)
    # One frame in three may depart (a blurred or glaring frame, a drop on the lens): the static test
    # reads the deviation of the (N - 1 - (N - 1) // 3)-th closest frame.
    n_out = (n - 1) // 3
    stats["outlier_frames_allowed"] = n_out
    k = n - 1 - n_out
    dev_static = np.sort(dev, axis=-1)[..., k] if n_out else dev.max(axis=-1)
    chroma_static = np.sort(dev_chroma, axis=-1)[..., k] if n_out else dev_chroma.max(axis=-1)
    motion = float(np.mean(dev_max > params.change_level))
    stats["motion_share"] = motion
    if motion < params.min_motion_share:
        return (
            None,
            f"the scene barely moves across the {n} sampled frames: {motion:.1%} of the image changes by more than "
            f"{params.change_level:g} grey levels (need {params.min_motion_share:.0%}); with a parked vehicle the body "
            "cannot be told from the world",
            stats,
        )
    # Static pixels form candidate regions; a region counts only with evidence: pixels with texture
    # that keep their values (a featureless surface, sky or asphalt, cannot prove it does not move).
    static = ((dev_static <= tol) & (chroma_static <= params.chroma_tol)).astype(np.uint8)
    kernel3 = np.ones((3, 3), np.uint8)
    # The gradient counts only where its whole 3x3 support is static: the edge between a featureless
    # static patch and the moving world is not texture of the patch.
    static_core = cv2.erode(static, kernel3, borderType=cv2.BORDER_REPLICATE) > 0
    evidence = (_gradient(med) >= params.texture_min) & static_core
    candidates = cv2.morphologyEx(static, cv2.MORPH_OPEN, kernel3)
    n_lab, labels, comp, _ = cv2.connectedComponentsWithStats(candidates, connectivity=8)
    ev_count = np.bincount(labels.ravel(), weights=evidence.ravel(), minlength=n_lab)
    bottom = np.zeros(n_lab, bool)
    bottom[np.unique(labels[-1])] = True
    # Side contact counts in the lower half only: a body seen at a side border (a wing, a mirror arm)
    # reaches down there, while a vehicle that drives alongside at the ego's speed (static in the image
    # too) is seen higher up.
    side = np.zeros(n_lab, bool)
    side[np.unique(labels[h // 2 :, 0])] = True
    side[np.unique(labels[h // 2 :, -1])] = True
    top = np.zeros(n_lab, bool)
    top[np.unique(labels[0])] = True
    area = comp[:, cv2.CC_STAT_AREA].astype(np.float64)
    keep = (
        (bottom | side)
        & ~top
        & (area >= params.min_area_share * w * h)
        & (ev_count >= np.maximum(params.min_evidence_px, params.min_evidence_share * area))
    )
    keep[0] = False  # label 0: the non-candidate pixels
    stats["components"] = int(keep.sum())
    if not keep.any():
        return np.zeros((h, w), bool), "no static, textured region at the bottom or side border", stats
    mask = keep[labels].astype(np.uint8)
    ellipse5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, ellipse5)
    mask = _fill_holes(mask)
    if params.margin_px > 0:
        k = 2 * params.margin_px + 1
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    share = float(mask.mean())
    stats["share"] = share
    if share > params.max_area_share:
        return (
            None,
            f"the static region covers {share:.0%} of the image (more than {params.max_area_share:.0%}): the scene "
            "did not move enough to separate the body from the world",
            stats,
        )
    return mask.astype(bool), f"static, textured region at the image border over {n} frames", stats


def _usable_frames(frames: list[np.ndarray], min_frames: int) -> tuple[list[np.ndarray], list[str]]:
    """The frames without a frame-wide defect, and what was dropped: a blurred frame (camera shake:
    Laplacian variance below 40 % of the frames' median) smears the body's own texture too, and a
    clipped one (over 30 % of the pixels at <= 5 or >= 250 grey, 20 points above the median frame)
    has lost it; either would break the static test on the very pixels that are evidence. Never
    drops below ``min_frames`` (the worst frames go first)."""
    grey = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
    sharp = np.array([cv2.Laplacian(g, cv2.CV_32F).var() for g in grey])
    clipped = np.array([np.mean((g <= 5) | (g >= 250)) for g in grey])
    bad_sharp = sharp < 0.4 * np.median(sharp)
    bad_clip = (clipped > 0.3) & (clipped > np.median(clipped) + 0.2)
    badness = np.where(bad_sharp | bad_clip, np.maximum(1.0 - sharp / max(np.median(sharp), 1e-9), clipped), 0.0)
    order = [int(i) for i in np.argsort(-badness, kind="stable") if badness[i] > 0]
    drop = set(order[: max(0, len(frames) - min_frames)])
    why = [f"frame {i}: {'blurred' if bad_sharp[i] else 'clipped'}" for i in sorted(drop)]
    return [f for i, f in enumerate(frames) if i not in drop], why


def _gradient(image: np.ndarray) -> np.ndarray:
    """Gradient magnitude (Sobel 3x3, grey levels per pixel) of a float image."""
    g = np.ascontiguousarray(image, dtype=np.float32)
    return np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)) / 8.0


def _median_last(x: np.ndarray) -> np.ndarray:
    """The median over the last axis (a few frames): a sort of the short contiguous axis is ~15x
    faster than ``np.median``'s partition there."""
    s = np.sort(x, axis=-1)
    n = s.shape[-1]
    if n % 2:
        return s[..., n // 2].astype(np.float32)
    return 0.5 * (s[..., n // 2 - 1].astype(np.float32) + s[..., n // 2].astype(np.float32))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the background regions that cannot reach the top border without crossing the mask (uint8
    0/1 in and out): the body is seen from below and the sides, so a gap enclosed by the body and the
    bottom or side border (a glint, a non-static spot on the lip) is body too."""
    h, w = mask.shape
    padded = np.pad(mask.astype(np.uint8), 1, constant_values=1)
    padded[0, :] = 0
    flood = (padded == 0).astype(np.uint8)
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    out = mask.copy()
    out[flood[1:-1, 1:-1] == 1] = 1
    return out


def _upsample(mask: np.ndarray, width: int, height: int, margin_px: int = 0) -> np.ndarray:
    """The working-resolution mask at (height, width), grown by ``margin_px`` full-resolution pixels."""
    if mask.shape != (height, width):
        mask = cv2.resize(mask.astype(np.float32), (int(width), int(height)), interpolation=cv2.INTER_LINEAR) >= 0.5
    if margin_px > 0 and mask.any():
        k = 2 * margin_px + 1
        mask = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    return mask.astype(bool)


def _cameras_by_name(frames: Sequence[Frame]) -> dict[str, list[Camera]]:
    out: dict[str, list[Camera]] = {}
    for fr in frames:
        for cam in fr.cameras:
            out.setdefault(cam.name, []).append(cam)
    return out


def compute_scene_masks(
    frames_sample: Sequence[Frame],
    cameras: Iterable[str] | None = None,
    params: SelfMaskParams = SelfMaskParams(),
) -> dict[str, SelfMask]:
    """The data method for the cameras of a scene: ``{camera name: SelfMask}`` (``source`` ``"data"`` or
    ``"none"`` with the reason).

    ``frames_sample``: frames of one scene (:class:`~labelgen.types.Frame`; at most
    ``params.max_frames`` spread over them are read, see :func:`sample_frames`); ``cameras``: the
    camera names to compute (default: every camera in the frames). Only the images are read
    (``Camera.read_bytes``, decoded at reduced size); a camera with ``error`` or an unreadable image
    skips that frame (counted in ``stats["skipped"]``).
    """
    by_name = _cameras_by_name(sample_frames(frames_sample, params.max_frames))
    names = list(by_name) if cameras is None else list(cameras)
    out: dict[str, SelfMask] = {}
    for name in names:
        cams = [c for c in by_name.get(name, []) if c.error is None]
        if not cams:
            ref = by_name.get(name, [None])[0]
            w, h = (ref.width, ref.height) if ref is not None else (0, 0)
            out[name] = SelfMask.none(name, w, h, f"camera {name} has no usable image in the sampled frames")
            continue
        width, height = cams[0].width, cams[0].height
        images, skipped = [], []
        for cam in cams:
            try:
                img = _decode_small(cam, params.work_width)
            except Exception as exc:  # noqa: BLE001 - one bad image only costs the mask a frame
                skipped.append(str(exc) or type(exc).__name__)
                continue
            if images and img.shape != images[0].shape:
                skipped.append(f"{cam.image_path}: size differs from the camera's other frames")
                continue
            images.append(img)
        mask, reason, stats = masks_from_images(images, params)
        stats["skipped"] = len(skipped)
        stats["image_paths"] = [c.image_path for c in cams]
        if mask is None:
            out[name] = SelfMask.none(name, width, height, reason, **stats)
        else:
            full = _upsample(mask, width, height, params.full_margin_px)
            out[name] = SelfMask(name, full, "data", reason, stats)
    return out


# --- supplied files and known geometry ----------------------------------------------------------


def load_mask_file(path: str | Path, width: int, height: int) -> np.ndarray:
    """A supplied mask image (PNG or any format OpenCV reads; any bit depth; non-zero in any channel
    = body) as a bool (height, width) array, resized with nearest-neighbour sampling when its size
    differs (a mask drawn on a downscaled image)."""
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot read the self-mask image (expected a PNG, non-zero = ego body)")
    m = img.any(axis=-1) if img.ndim == 3 else img != 0
    if m.shape != (height, width):
        m = cv2.resize(m.astype(np.uint8), (int(width), int(height)), interpolation=cv2.INTER_NEAREST) > 0
    return m.astype(bool)


def file_masks(
    mask_dir: str | Path, cameras: Mapping[str, tuple[int, int]], scene: str | None = None
) -> dict[str, SelfMask]:
    """Supplied masks for ``cameras`` (``{name: (width, height)}``): ``<mask_dir>/<scene>/<name>.png``
    if it exists, else ``<mask_dir>/<name>.png``; a camera without a file gets ``source = "none"``."""
    root = Path(mask_dir)
    out: dict[str, SelfMask] = {}
    for name, (w, h) in cameras.items():
        cands = ([root / scene / f"{name}.png"] if scene else []) + [root / f"{name}.png"]
        path = next((p for p in cands if p.is_file()), None)
        if path is None:
            out[name] = SelfMask.none(name, w, h, f"no mask file for camera {name} in {root}")
        else:
            out[name] = SelfMask(name, load_mask_file(path, w, h), "file", f"supplied mask {path}", {"path": str(path)})
    return out


@dataclass(frozen=True)
class KnownBody:
    """A body known from geometry: per camera, the mask image rendered from the body model (the
    synthetic world renders its ego body through each camera and stores the result)."""

    masks: Mapping[str, Path]


def synthetic_ego_body(root: str | Path, scene: str) -> KnownBody | None:
    """The ego body of a scene of a synthetic world (``root/truth/world.json``, written by
    :func:`labelgen.synthetic.generate_world`, with the body rendered per camera into
    ``truth/egomask_<scene>_<camera>.png``), or ``None`` (not a synthetic world, or no body)."""
    wj = Path(root) / "truth" / "world.json"
    if not wj.is_file():
        return None
    try:
        info = json.loads(wj.read_text())
    except json.JSONDecodeError:
        return None
    if info.get("generator") != "labelgen.synthetic":
        return None
    for sc in info.get("scenes", []):
        if sc.get("name") == scene and sc.get("ego_body"):
            cams = (sc["ego_body"].get("cameras") or {}).keys()
            paths = {c: Path(root) / "truth" / f"egomask_{scene}_{c}.png" for c in cams}
            return KnownBody({c: p for c, p in paths.items() if p.is_file()})
    return None


def geometry_masks(body: KnownBody, cameras: Sequence[Camera]) -> dict[str, SelfMask]:
    """The masks of a known body (:class:`KnownBody`) for each camera (one per name); a camera
    that does not see the body gets an empty mask of the ``geometry`` source."""
    out: dict[str, SelfMask] = {}
    for cam in cameras:
        if cam.name in out:
            continue
        if cam.error is not None:
            out[cam.name] = SelfMask.none(cam.name, cam.width, cam.height, f"camera {cam.name}: {cam.error}")
            continue
        path = body.masks.get(cam.name)
        if path is None:
            m = np.zeros((cam.height, cam.width), bool)
            out[cam.name] = SelfMask(cam.name, m, "geometry", "the known ego body is not seen by this camera")
        else:
            m = load_mask_file(path, cam.width, cam.height)
            out[cam.name] = SelfMask(
                cam.name, m, "geometry", f"known ego body model rendered through the calibration ({path.name})"
            )
    return out


def resolve_mode(mode: str, dataset: str, mask_dir: str = "", body_known: bool = False) -> list[str]:
    """The sources to try, in order, for a ``[selfmask] mode`` (:data:`MODES`): ``off`` none; ``data``,
    ``file`` (needs ``mask_dir``), ``geometry`` that one; ``auto``: a supplied file when ``mask_dir`` is
    set, then a known body model, then the data method for datasets that need it
    (:data:`DATA_BY_DEFAULT`, i.e. DDAD); any other dataset gets nothing unless asked."""
    if mode not in MODES:
        raise ValueError(f"selfmask mode must be one of {', '.join(MODES)}, not {mode!r}")
    if mode == "off":
        return []
    if mode == "file":
        if not mask_dir:
            raise ValueError('selfmask mode "file" needs dir = the folder of <camera>.png masks')
        return ["file"]
    if mode in ("data", "geometry"):
        return [mode]
    order = ["file"] if mask_dir else []
    if body_known:
        order.append("geometry")
    if dataset.lower() in DATA_BY_DEFAULT:
        order.append("data")
    return order


class SceneMaskCache:
    """Masks per ``(scene key, camera)``: in memory (thread-safe), and as ``.npz`` files under
    ``disk_dir`` (default ``$LABELGEN_CACHE_DIR/selfmask`` when that variable is set, else none).
    The scene key must name the dataset too (e.g. its identity digest plus the scene id)."""

    def __init__(self, disk_dir: str | Path | None = None) -> None:
        if disk_dir is None and os.environ.get("LABELGEN_CACHE_DIR"):
            disk_dir = Path(os.environ["LABELGEN_CACHE_DIR"]) / "selfmask"
        self.disk_dir = Path(disk_dir) if disk_dir else None
        self._mem: dict[tuple[str, str], SelfMask] = {}
        self._lock = threading.Lock()

    def _file(self, key: tuple[str, str]) -> Path | None:
        if self.disk_dir is None:
            return None
        digest = hashlib.sha256("\0".join(key).encode()).hexdigest()[:32]
        return self.disk_dir / f"{digest}.npz"

    def get(self, key: tuple[str, str]) -> SelfMask | None:
        with self._lock:
            hit = self._mem.get(key)
        if hit is not None:
            return hit
        path = self._file(key)
        if path is None or not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                shape = tuple(int(v) for v in z["shape"])
                mask = np.unpackbits(z["bits"])[: shape[0] * shape[1]].reshape(shape).astype(bool)
                meta = json.loads(str(z["meta"]))
            sm = SelfMask(key[1], mask, meta["source"], meta["reason"], meta["stats"])
        except Exception:  # noqa: BLE001 - a damaged cache file is recomputed
            return None
        with self._lock:
            self._mem[key] = sm
        return sm

    def put(self, key: tuple[str, str], sm: SelfMask) -> None:
        with self._lock:
            self._mem[key] = sm
        path = self._file(key)
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps({"source": sm.source, "reason": sm.reason, "stats": _jsonable(sm.stats)})
        tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp.npz")
        np.savez_compressed(tmp, bits=np.packbits(sm.mask.ravel()), shape=np.array(sm.mask.shape), meta=np.array(meta))
        os.replace(tmp, path)

    def clear(self) -> None:
        with self._lock:
            self._mem.clear()


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


_DEFAULT_CACHE: SceneMaskCache | None = None


def _default_cache() -> SceneMaskCache:
    global _DEFAULT_CACHE
    if _DEFAULT_CACHE is None:
        _DEFAULT_CACHE = SceneMaskCache()
    return _DEFAULT_CACHE


def scene_masks(
    frames: Sequence[Frame],
    *,
    scene_key: str,
    dataset: str,
    mode: str = "auto",
    mask_dir: str = "",
    scene: str | None = None,
    body=None,
    params: SelfMaskParams = SelfMaskParams(),
    cache: SceneMaskCache | None = None,
) -> dict[str, SelfMask]:
    """The masks of every camera of a scene for a ``[selfmask]`` config: ``{camera name: SelfMask}``
    (empty for ``mode = "off"`` or when ``auto`` has no source for the dataset).

    ``frames``: the scene's frames (only a sample is read); ``scene_key``: unique across datasets
    (cache key); ``scene``: the scene id for per-scene mask files; ``body``: a known body model for
    the ``geometry`` source (e.g. :func:`synthetic_ego_body`). Sources are tried in the order of
    :func:`resolve_mode`; a camera whose source gives ``none`` falls through to the next one, and
    keeps the last ``none`` (with its reason) if all do. Results are cached per (scene key, camera).
    """
    order = resolve_mode(mode, dataset, mask_dir, body is not None)
    if not order:
        return {}
    cache = cache if cache is not None else _default_cache()
    frames = list(frames)
    first: dict[str, Camera] = {}
    for fr in frames:
        for cam in fr.cameras:
            first.setdefault(cam.name, cam)
    tag = f"{mode}|{mask_dir}|{params.digest()}|{'body' if body is not None else ''}"
    out: dict[str, SelfMask] = {}
    todo = []
    for name in first:
        hit = cache.get((f"{scene_key}|{tag}", name))
        if hit is not None:
            out[name] = hit
        else:
            todo.append(name)
    results: dict[str, SelfMask] = {}
    for source in order:
        names = [n for n in todo if n not in results or results[n].source == "none"]
        if not names:
            break
        if source == "file":
            got = file_masks(mask_dir, {n: (first[n].width, first[n].height) for n in names}, scene)
        elif source == "geometry":
            got = geometry_masks(body, [first[n] for n in names]) if body is not None else {}
        else:
            got = compute_scene_masks(frames, names, params)
        for n, sm in got.items():
            if n not in results or results[n].source == "none":
                results[n] = sm
    for name in todo:
        sm = results.get(name) or SelfMask.none(name, first[name].width, first[name].height, "no source gave a mask")
        cache.put((f"{scene_key}|{tag}", name), sm)
        out[name] = sm
    return {n: out[n] for n in first}


# --- applying a mask ----------------------------------------------------------------------------


def _as_mask(mask: SelfMask | np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    """The bool array of ``mask`` (checked against the image ``shape``), or None when it masks nothing."""
    if mask is None:
        return None
    m = mask.mask if isinstance(mask, SelfMask) else np.asarray(mask, dtype=bool)
    if m.shape != tuple(shape):
        raise ValueError(f"self mask has shape {m.shape}, the image {tuple(shape)}")
    return m if m.any() else None


def apply_to_sparse(sparse: SparseDepth, mask: SelfMask | np.ndarray | None) -> SparseDepth:
    """The LiDAR pixels of ``sparse`` outside the mask (a new :class:`SparseDepth`; the same object when
    the mask is ``None`` or empty). The mask must have the image's shape."""
    m = _as_mask(mask, sparse.shape)
    if m is None:
        return sparse
    keep = ~np.take(m.reshape(-1), sparse.lin)
    if keep.all():
        return sparse
    return SparseDepth(lin=sparse.lin[keep], depth=sparse.depth[keep], width=sparse.width, height=sparse.height)


def apply_to_dense(depth: np.ndarray, mask: SelfMask | np.ndarray | None) -> np.ndarray:
    """A copy of the (H, W) depth image with 0 (no value) inside the mask (the input itself when the
    mask is ``None`` or empty)."""
    depth = np.asarray(depth)
    m = _as_mask(mask, depth.shape[:2])
    if m is None:
        return depth
    out = depth.copy()
    out[m] = 0
    return out
