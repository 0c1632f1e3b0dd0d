"""The shards as PyTorch datasets: DVGT clips (T consecutive 2 Hz frames x N cameras of one scene)
and the DVGT training sampler (batches over several weighted label folders).

Public: :class:`Clips`, :class:`DVGTBatches`, :class:`DVGTSampler`, :class:`BatchPlan`,
:func:`fit_view`, :func:`crop_size`, :func:`resized_size`, :func:`scale_intrinsics`,
:func:`resize_depth_nearest`, :func:`resize_sparse_depth`.

The sampler (docs/training.md): ``DVGTSampler(data, batches=N, seed=s)`` draws one
:class:`BatchPlan` per batch in the main process -- a folder by weight, a scene, v views in
``[2, the folder's cameras]``, ``floor(48 / v)`` consecutive frames, a short side in 144..224
(falling back to the largest multiple of 16 that fits) -- from ``default_rng([seed, epoch, i])``;
``DVGTBatches[plan]`` loads the batch: images resized to a long side of 518 and centre-cropped to
512 x short, intrinsics scaled and shifted, labels only cropped when stored at the resized size
(else resampled without blending), points in the ego frame of the batch's first frame. Use
``DataLoader(data, sampler=sampler, batch_size=None, num_workers=k)``: the same batches for any k.

``Clips(OUT, frames=T, views=N, stride=1, accepted_only=False, size=None)[i]`` is a dict:

=============  ====================  =======  ===================================================
key            shape                 dtype    meaning
=============  ====================  =======  ===================================================
images         (T, N, 3, H, W)       uint8    RGB, from the shard's ``image`` column when embedded,
                                              else from the dataset root (``image_root`` or the
                                              ``root`` recorded in the shard)
points         (T, N, H, W, 3)       float32  label points in the reference ego frame (the ego
                                              frame of the scene's first frame); 0 where invalid
valid          (T, N, H, W)          bool     pixel has a depth (dense label, or LiDAR fallback)
                                              and a finite point; all False for an image
                                              whose K or poses are not finite
dense          (T, N)                bool     the dense label was accepted; where False, points
                                              and valid come from the sparse LiDAR depth (DVGT)
ego_poses      (T, 4, 4)             float64  ``T_reference_frame``: frame t's ego pose in the
                                              reference frame (``p_ref = ego_poses[t] @ p_t``);
                                              ego_poses[0] is the identity for a clip starting at
                                              the scene's first frame
intrinsics     (T, N, 3, 3)          float64  K of every image after the resize
timestamps_us  (T, N)                int64    camera timestamps
frame_index    (T,)                  int64    the frames of the clip
scene          str                            scene id
cameras        list[str]                      the N camera names, in view order
=============  ====================  =======  ===================================================

Clips read through :class:`labelgen.reader.LabelSet`: the label columns come from the scene's label
shard and ``accepted`` (hence ``dense`` and ``accepted_only``) from its current verdict table, so a
re-judged build (``labelgen build --refilter``) gives other clips without a shard being rewritten.

Frame poses and the reference frame are those of :class:`labelgen.reader.LabelSet` (the keyframe /
LiDAR ego pose, column ``frame_T_world_ego``, with the documented fallback). Points of camera c in
frame t go through that camera's own ``T_world_ego`` at its timestamp, not the keyframe pose.

Integrity: ``Clips`` opens the build through :class:`labelgen.reader.LabelSet`, so the same cheap
checks run by default (manifest consistent with itself and with ``OUT/records``, every file of the
scenes present with its listed size, footers of a supported schema version); ``verify=True`` adds
the sha256 of every file and the cross-checks of ``LabelSet(verify=True)``. No sample marks a
non-finite point valid: an image whose ``K``, distortion, ``T_ego_cam``, ``T_world_ego`` or
``frame_T_world_ego`` is not finite (:func:`labelgen.reader.geometry_finite`) has ``valid`` all
False and ``points`` 0, and so has every pixel whose point is not finite (e.g. the scene's reference
pose is not); ``ego_poses`` and ``intrinsics`` keep the stored values, NaN included.

Clip rules (all documented in docs/schema.md):

* A clip is T frames with consecutive ``frame_index`` values; clip starts are 0, stride, 2*stride...
  of each scene's sorted frames. A scene with fewer than T frames gives no clip (it is skipped and
  listed in :attr:`Clips.skipped_scenes`); a window with a missing frame is skipped too.
* Cameras: ``cameras=[...]`` if given, else the first N cameras of the scene's first frame in shard
  row order (the adapter's order; nuScenes: CAM_FRONT_LEFT, CAM_FRONT, CAM_FRONT_RIGHT,
  CAM_BACK_LEFT, CAM_BACK, CAM_BACK_RIGHT). Every clip image must exist.
* Rows with an ``error`` have neither a label nor always an image: clips containing one are skipped.
  With ``accepted_only=True`` only clips whose T x N images are all accepted are kept.
* ``size=(H, W)`` resizes every view: images with area (down) / bilinear (up) interpolation, dense
  depth by nearest pixel centre, sparse LiDAR depth by scattering every LiDAR pixel into the target
  pixel containing its centre (nearest return wins, so no LiDAR point is lost to subsampling), then
  unprojection with the scaled intrinsics. With the pixel convention ``[i, i+1)``, scaling the
  image by ``sx = W'/W`` maps ``u`` to ``u * sx``, hence ``fx' = fx sx``, ``cx' = cx sx`` (no
  half-pixel term), ``fy' = fy sy``, ``cy' = cy sy``; distortion coefficients are unchanged (they act
  on normalised coordinates). Without ``size`` all N views must share one label size.
* Labels are read at the size they were stored at (``label_width x label_height`` with ``K_label``,
  ``[output] label_long_side``; the image size for full-resolution builds): without ``size`` that
  is the clip's size (images are resized to it, labels used as stored); with a ``size`` that differs,
  labels are resampled from the stored size as above, with ``K_label`` scaled.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labelgen.errors import require_extra

try:
    import torch
    from torch.utils.data import Dataset, Sampler
except ImportError:  # without torch: a MissingExtraError naming labelgen[torch]
    require_extra("torch", "torch", "labelgen.torch (the PyTorch datasets of a build)")
    raise

from labelgen.geometry import inv_T, pixel_rays
from labelgen.reader import (
    LabelSet,
    ReaderError,
    frame_poses_of,
    geometry_finite,
    row_K_label,
    row_label_size,
)
from labelgen.resample import resample_depth, resample_sparse, scale_K

__all__ = [
    "Clips",
    "DVGTBatches",
    "DVGTSampler",
    "BatchPlan",
    "fit_view",
    "crop_size",
    "resized_size",
    "scale_intrinsics",
    "resize_depth_nearest",
    "resize_sparse_depth",
]

_RAY_CACHE_ENTRIES = 32
_GEOMETRY = ("K", "K_label", "distortion", "T_ego_cam", "T_world_ego", "frame_T_world_ego")
_LABEL = ("width", "height", "K", "label_width", "label_height", "K_label")


def scale_intrinsics(K: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """K of an image resized from ``width x height`` to ``new_width x new_height`` (pixel-edge convention)."""
    sx, sy = new_width / width, new_height / height
    S = np.diag([sx, sy, 1.0])
    return S @ np.asarray(K, dtype=np.float64)


def _nearest_index(n_src: int, n_dst: int) -> np.ndarray:
    # Source pixel containing the centre of each target pixel: floor((i' + 0.5) * n_src / n_dst).
    return np.minimum(((np.arange(n_dst) + 0.5) * (n_src / n_dst)).astype(np.int64), n_src - 1)


def resize_depth_nearest(depth: np.ndarray, new_height: int, new_width: int) -> np.ndarray:
    """Dense depth at ``(new_height, new_width)``: each target pixel takes the source pixel holding its centre."""
    h, w = depth.shape
    if (h, w) == (new_height, new_width):
        return depth
    return depth[np.ix_(_nearest_index(h, new_height), _nearest_index(w, new_width))]


def resize_sparse_depth(depth: np.ndarray, new_height: int, new_width: int) -> np.ndarray:
    """Sparse depth (0 = none) at a new size: every value goes to the target pixel containing its
    pixel centre; where several land in one pixel the nearest (smallest depth) wins."""
    h, w = depth.shape
    if (h, w) == (new_height, new_width):
        return depth
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols]
    tr = np.minimum(((rows + 0.5) * (new_height / h)).astype(np.int64), new_height - 1)
    tc = np.minimum(((cols + 0.5) * (new_width / w)).astype(np.int64), new_width - 1)
    flat = np.full(new_height * new_width, np.inf, dtype=np.float32)
    np.minimum.at(flat, tr * new_width + tc, z)
    flat[~np.isfinite(flat)] = 0.0
    return flat.reshape(new_height, new_width)


@dataclass
class _View:
    """Everything about one clip image except its blobs (from the scene's non-blob columns)."""

    row: int  # row number in the scene table
    K: np.ndarray  # of the stored labels (K_label)
    distortion: np.ndarray | None
    T_world_cam: np.ndarray
    width: int  # of the stored labels (label_width)
    height: int
    image_width: int
    image_height: int
    accepted: bool
    timestamp_us: int
    finite: bool  # the geometry can place points (reader.geometry_finite); False: no valid pixel


def _points_in(out: np.ndarray, rays: np.ndarray, depth: np.ndarray, ok: np.ndarray, T_out_cam: np.ndarray) -> None:
    """Write ``T_out_cam @ (rays * depth)`` into ``out`` (H, W, 3) float32 where ``ok``, 0 elsewhere;
    pixels whose point is not finite (or does not fit float32) are cleared from ``ok`` (in place).

    ``rays`` is (H * W, 3) float32. ``cv2.transform`` applies the 3x4 affine in one C pass: numpy's
    (N, 3) @ (3, 3) matmul does not use BLAS for such thin shapes and was ~8x slower at 480x270
    (float32 output: reference-frame coordinates stay within a few hundred metres, ~15 µm steps).
    """
    cam = rays * depth.reshape(-1, 1)
    moved = cv2.transform(cam.reshape(-1, 1, 3), np.ascontiguousarray(T_out_cam[:3, :4]))
    flat = out.reshape(-1, 3)
    flat[...] = moved.reshape(-1, 3)
    keep = ok.reshape(-1)
    keep &= np.isfinite(flat).all(axis=1)
    flat[~keep] = 0.0


class Clips(Dataset):
    """DVGT clips of a labelgen build as a ``torch.utils.data.Dataset`` (see the module docstring).

    Args:
        out: the build folder (``OUT``, with ``manifest.json``).
        frames: T, frames per clip (consecutive 2 Hz keyframes).
        views: N, cameras per clip.
        stride: frames between the starts of consecutive clips of a scene.
        accepted_only: keep only clips whose images all carry an accepted dense label.
        size: ``(H, W)`` to resize every view to, or None.
        cameras: explicit camera names (N of them), instead of the first N in shard order.
        scenes: only these scene ids (the other scenes' files are not opened).
        image_root: where the dataset images live, overriding the recorded root.
        verify: also re-hash every shard and verdict table of the scenes and cross-check their
            records, hashes, thresholds and counts (``LabelSet(verify=True)``); the cheap checks of
            :class:`labelgen.reader.LabelSet` run always.
    """

    def __init__(
        self,
        out: str | Path,
        frames: int,
        views: int,
        stride: int = 1,
        accepted_only: bool = False,
        size: tuple[int, int] | None = None,
        cameras: Sequence[str] | None = None,
        scenes: Sequence[str] | None = None,
        image_root: str | Path | None = None,
        verify: bool = False,
    ) -> None:
        if frames < 1 or views < 1 or stride < 1:
            raise ValueError(f"Clips: frames, views and stride must be >= 1, got {frames}, {views}, {stride}")
        if cameras is not None and len(cameras) != views:
            raise ValueError(f"Clips: {len(cameras)} cameras given for views={views}")
        if size is not None and (len(size) != 2 or min(size) < 1):
            raise ValueError(f"Clips: size must be (height, width) in pixels, got {size!r}")
        self.labels = LabelSet(out, image_root=image_root, scenes=scenes, verify=verify)
        self.frames, self.views, self.stride = int(frames), int(views), int(stride)
        self.accepted_only = bool(accepted_only)
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.skipped_scenes: dict[str, str] = {}
        self._clips: list[tuple[str, list[int], list[list[_View]], list[str]]] = []
        self._T_ref: dict[str, np.ndarray] = {}
        self._rays: OrderedDict[tuple, np.ndarray] = OrderedDict()
        for scene in scenes if scenes is not None else self.labels.scenes:
            self._index_scene(scene, cameras)
        if not self._clips:
            raise ReaderError(
                f"{out}: no clip of {frames} frames x {views} views"
                f"{' (accepted only)' if accepted_only else ''}; skipped scenes: "
                + "; ".join(f"{s}: {why}" for s, why in self.skipped_scenes.items())
            )

    # -- index --------------------------------------------------------------------------------
    def _index_scene(self, scene: str, cameras: Sequence[str] | None) -> None:
        table = self.labels.scene_table(scene)
        col = {name: table.column(name).to_pylist() for name in table.column_names}
        frame_idx = col["frame_index"]
        if not frame_idx:
            self.skipped_scenes[scene] = "no rows"
            return
        first = min(frame_idx)
        order = [c for f, c in zip(frame_idx, col["camera"]) if f == first]
        cams = list(cameras) if cameras is not None else order[: self.views]
        if len(cams) < self.views:
            self.skipped_scenes[scene] = f"only {len(cams)} cameras ({', '.join(cams)}) for views={self.views}"
            return
        where = {(f, c): i for i, (f, c) in enumerate(zip(frame_idx, col["camera"]))}
        frames = sorted(set(frame_idx))
        if len(frames) < self.frames:
            self.skipped_scenes[scene] = f"{len(frames)} frames < frames={self.frames}"
            return
        self._T_ref[scene] = self.labels.reference_pose(scene)
        n_before = len(self._clips)
        for start in range(0, len(frames) - self.frames + 1, self.stride):
            window = frames[start : start + self.frames]
            if window[-1] - window[0] != self.frames - 1:
                continue  # a frame is missing inside the window
            views: list[list[_View]] = []
            ok = True
            for f in window:
                per_frame = []
                for cam in cams:
                    i = where.get((f, cam))
                    if i is None or col["error"][i] is not None or (self.accepted_only and not col["accepted"][i]):
                        ok = False
                        break
                    dist = col["distortion"][i]
                    with np.errstate(invalid="ignore", over="ignore"):  # non-finite poses: finite=False below
                        T_world_cam = np.asarray(col["T_world_ego"][i], np.float64).reshape(4, 4) @ np.asarray(
                            col["T_ego_cam"][i], np.float64
                        ).reshape(4, 4)
                    label = {name: col[name][i] for name in _LABEL if name in col}
                    label_w, label_h = row_label_size(label)
                    per_frame.append(
                        _View(
                            row=i,
                            K=row_K_label(label),
                            distortion=None if not dist else np.asarray(dist, np.float64),
                            T_world_cam=T_world_cam,
                            width=label_w,
                            height=label_h,
                            image_width=int(col["width"][i]),
                            image_height=int(col["height"][i]),
                            accepted=bool(col["accepted"][i]),
                            timestamp_us=int(col["timestamp_us"][i]),
                            finite=geometry_finite({name: col[name][i] for name in _GEOMETRY if name in col}),
                        )
                    )
                if not ok:
                    break
                views.append(per_frame)
            if not ok:
                continue
            if self.size is None and len({(v.height, v.width) for fr in views for v in fr}) > 1:
                raise ReaderError(
                    f"scene {scene}: cameras {', '.join(cams)} have different label sizes; pass size=(H, W) to Clips"
                )
            self._clips.append((scene, window, views, cams))
        if len(self._clips) == n_before:
            why = "accepted_only and every window has a rejected image" if self.accepted_only else "no complete window"
            self.skipped_scenes[scene] = f"{why} (missing frames/cameras or error rows)"

    def __len__(self) -> int:
        return len(self._clips)

    # -- items --------------------------------------------------------------------------------
    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self._clips) <= index < len(self._clips):
            raise IndexError(f"clip {index} out of range ({len(self._clips)} clips)")
        scene, window, views, cams = self._clips[index]
        T, N = self.frames, self.views
        H, W = self.size if self.size is not None else (views[0][0].height, views[0][0].width)
        images = np.empty((T, N, 3, H, W), np.uint8)
        points = np.zeros((T, N, H, W, 3), np.float32)
        valid = np.zeros((T, N, H, W), bool)
        dense = np.zeros((T, N), bool)
        intrinsics = np.empty((T, N, 3, 3), np.float64)
        stamps = np.empty((T, N), np.int64)
        T_ref_world = inv_T(self._T_ref[scene])
        frame_poses = self.labels.frame_poses(scene)
        ego_poses = np.stack([T_ref_world @ frame_poses[f] for f in window])
        rows = self._rows(scene, [v.row for fr in views for v in fr])
        for t in range(T):
            for n in range(N):
                v = views[t][n]
                row = rows[v.row]
                img = self.labels.read_image(row)
                if img.shape[:2] != (v.image_height, v.image_width):
                    raise ReaderError(
                        f"{self.labels.image_path(row) if row['image'] is None else 'embedded image'}: "
                        f"{img.shape[1]}x{img.shape[0]} but the shard says {v.image_width}x{v.image_height}"
                    )
                if (H, W) != (v.image_height, v.image_width):
                    shrink = H * W < v.image_height * v.image_width
                    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
                images[t, n] = img.transpose(2, 0, 1)
                K = scale_intrinsics(v.K, v.width, v.height, W, H)
                intrinsics[t, n] = K
                stamps[t, n] = v.timestamp_us
                dense[t, n] = v.accepted and row["depth"] is not None
                if not v.finite:
                    continue  # non-finite K or pose: no valid point (points 0, valid False)
                if dense[t, n]:
                    depth = resize_depth_nearest(self.labels.decode_depth(row), H, W)
                else:
                    # the stored LiDAR pixels, re-projected if the clip's size differs (nearest return wins)
                    depth = resample_sparse(self.labels.decode_lidar(row, sparse=True), W, H).to_dense()
                ok = depth > 0
                _points_in(points[t, n], self._ray_grid(K, v.distortion, W, H), depth, ok, T_ref_world @ v.T_world_cam)
                valid[t, n] = ok
        return {
            "images": torch.from_numpy(images),
            "points": torch.from_numpy(points),
            "valid": torch.from_numpy(valid),
            "dense": torch.from_numpy(dense),
            "ego_poses": torch.from_numpy(ego_poses),
            "intrinsics": torch.from_numpy(intrinsics),
            "timestamps_us": torch.from_numpy(stamps),
            "frame_index": torch.tensor(window, dtype=torch.int64),
            "scene": scene,
            "cameras": list(cams),
        }

    def _rows(self, scene: str, wanted: list[int]) -> dict[int, Any]:
        """Rows (lazy blobs) of the scene table positions ``wanted``."""
        frames = {self.labels.scene_table(scene).column("frame_index")[i].as_py() for i in wanted}
        out: dict[int, Any] = {}
        want = set(wanted)
        # Row numbers in the scene table equal row numbers in the shard (both in file order).
        for row in self.labels.rows(scene, frame_index=sorted(frames)):
            if row.index in want:
                out[row.index] = row
        return out

    def _ray_grid(self, K: np.ndarray, distortion: np.ndarray | None, width: int, height: int) -> np.ndarray:
        """(H * W, 3) float32 pixel-centre rays (z = 1) of a camera at the output size."""
        # Rays depend only on (K, distortion, size), shared by every frame of a camera: cache them.
        key = (K.tobytes(), None if distortion is None else distortion.tobytes(), width, height)
        rays = self._rays.get(key)
        if rays is None:
            rays = pixel_rays(K, width, height, distortion).reshape(-1, 3).astype(np.float32)
            self._rays[key] = rays
            while len(self._rays) > _RAY_CACHE_ENTRIES:
                self._rays.popitem(last=False)
        else:
            self._rays.move_to_end(key)
        return rays


# --- the DVGT training sampler ------------------------------------------------------------------

DVGT_MAX_IMAGES = 48
DVGT_LONG_SIDE = 518
DVGT_CROP_LONG = 512
DVGT_SHORT_SIZES: tuple[int, ...] = tuple(range(144, 225, 16))  # 144, 160, ..., 224
PATCH = 16


def resized_size(width: int, height: int, long_side: int = DVGT_LONG_SIDE) -> tuple[int, int]:
    """``(W', H')`` of a ``width x height`` image resized isotropically to a long side of ``long_side``
    (up or down), rounded half up as :func:`labelgen.resample.label_size` rounds: a build with
    ``[output] label_long_side = long_side`` stores its labels at exactly this size."""
    width, height, n = int(width), int(height), int(long_side)
    if width >= height:
        return n, max(1, (2 * height * n + width) // (2 * width))
    return max(1, (2 * width * n + height) // (2 * height)), n


def crop_size(
    sizes: Sequence[tuple[int, int]],
    short: int,
    long_side: int = DVGT_LONG_SIDE,
    crop_long: int = DVGT_CROP_LONG,
    patch: int = PATCH,
) -> tuple[int, int]:
    """``(width, height)`` of the centre crop of a batch whose images are ``sizes`` (``(W, H)`` before
    resizing): the long side ``crop_long``, the short side ``short`` where every resized image is that
    tall (or wide), else the largest multiple of ``patch`` that fits all of them (KITTI 1242x375
    resizes to 518x156: 144). Raises :class:`ReaderError` when the images do not share an orientation
    or nothing fits."""
    resized = [resized_size(w, h, long_side) for w, h in sizes]
    landscape = {w >= h for w, h in resized}
    if len(landscape) != 1:
        raise ReaderError(f"images of sizes {sorted(set(sizes))} mix landscape and portrait; one batch needs one shape")
    fits = min(min(w, h) for w, h in resized) // patch * patch
    if fits < patch or crop_long > long_side or crop_long % patch:
        raise ReaderError(f"no crop of {crop_long} x a multiple of {patch} fits images of sizes {sorted(set(sizes))}")
    s = min(int(short), fits)
    return (crop_long, s) if landscape.pop() else (s, crop_long)


def fit_view(
    image: np.ndarray,
    depth: np.ndarray | None,
    K_label: np.ndarray,
    label_size: tuple[int, int],
    out_size: tuple[int, int],
    long_side: int = DVGT_LONG_SIDE,
    sparse: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, bool]:
    """One view the DVGT way: resize isotropically to a long side of ``long_side``, centre-crop to
    ``out_size`` (``(W, H)``). Returns ``(image, depth, K, resampled)``.

    ``image`` (H0, W0, 3) is resized with area (down) / bilinear (up) interpolation. ``depth`` (at
    ``label_size`` with intrinsics ``K_label``; 0 = none) is only cropped when ``label_size`` is the
    resized size (a build with ``label_long_side = long_side``: ``resampled`` is False); else a dense
    label is reduced by :func:`labelgen.resample.resample_depth` (majority-valid footprint, nearest
    valid pixel) or enlarged by nearest pixel centre, and a sparse one (``sparse=True``: LiDAR) goes
    through :func:`labelgen.resample.resample_sparse` (nearest return per pixel): no rule blends a
    depth with another or with "no depth". ``K`` is ``K_label`` scaled to the resized size, then
    shifted by the crop offset: ``cx - x0``, ``cy - y0``.
    """
    h0, w0 = image.shape[:2]
    wr, hr = resized_size(w0, h0, long_side)
    out_w, out_h = out_size
    if out_w > wr or out_h > hr:
        raise ReaderError(f"crop {out_w}x{out_h} is larger than the {wr}x{hr} resized image")
    x0, y0 = (wr - out_w) // 2, (hr - out_h) // 2
    if (wr, hr) != (w0, h0):
        shrink = wr * hr < w0 * h0
        image = cv2.resize(image, (wr, hr), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    image = np.ascontiguousarray(image[y0 : y0 + out_h, x0 : x0 + out_w])
    lw, lh = label_size
    K = scale_K(K_label, lw, lh, wr, hr)
    K[0, 2] -= x0
    K[1, 2] -= y0
    resampled = (lw, lh) != (wr, hr)
    if depth is not None:
        if resampled and sparse:
            from labelgen.geometry import SparseDepth

            depth = resample_sparse(SparseDepth.from_dense(depth), wr, hr).to_dense()
        elif resampled and lw >= wr and lh >= hr:
            depth = resample_depth(depth, wr, hr)
        elif resampled:
            depth = resize_depth_nearest(depth, hr, wr)
        depth = np.ascontiguousarray(depth[y0 : y0 + out_h, x0 : x0 + out_w])
    return image, depth, K, resampled


@dataclass(frozen=True)
class BatchPlan:
    """What one batch holds, drawn by :class:`DVGTSampler` (picklable; a DataLoader sends it to a worker).

    ``source``: index of the label folder in :attr:`DVGTBatches.sources`; ``frames``: the T
    consecutive frame indices; ``cameras``: the V camera names (in the scene's camera order);
    ``size``: ``(W, H)`` of every image; ``short_drawn``: the short side drawn before the fall-back.
    """

    source: int
    scene: str
    frames: tuple[int, ...]
    cameras: tuple[str, ...]
    size: tuple[int, int]
    short_drawn: int
    epoch: int = 0
    index: int = 0


@dataclass
class _SceneIndex:
    cameras: tuple[str, ...]  # of the first frame, in shard row order
    frames: tuple[int, ...]  # frames with every camera present and no error row, sorted
    sizes: dict[str, tuple[int, int]]  # camera -> image (width, height)


class DVGTBatches(Dataset):
    """Training batches of several label folders, built the way DVGT trains (docs/training.md).

    A map-style dataset whose keys are :class:`BatchPlan` s: :class:`DVGTSampler` draws the plans
    (in the main process, from its seed and epoch), ``DVGTBatches[plan]`` loads one whole batch, so
    ``DataLoader(data, sampler=DVGTSampler(data, ...), batch_size=None, num_workers=k)`` yields the
    same batches for every ``k``.

    Args:
        sources: label folders and their weights (``{"labels/nuscenes": 2.0, "labels/kitti": 1.0}``),
            or a list of folders (equal weights) or of ``(folder, weight)`` pairs.
        long_side / crop_long / short_sizes / max_images / patch: the recipe (518, 512, 144..224
            in steps of 16, 48 images, 16 px patches).
        image_root: a mapping folder -> dataset root (or one root for all), as ``LabelSet(image_root=)``.
        verify: ``LabelSet(verify=True)`` for every folder.

    ``data[plan]`` is a dict (T frames x V views, H x W the plan's size):

    ==============  ===================  =======  ==============================================
    images          (T, V, 3, H, W)      uint8    RGB, resized and centre-cropped
    points          (T, V, H, W, 3)      float32  label points in the batch's reference frame (the
                                                  ego frame of its first frame); 0 where invalid
    valid           (T, V, H, W)         bool     pixel has a depth and a finite point
    dense           (T, V)               bool     accepted dense label (else LiDAR depth, sparse)
    intrinsics      (T, V, 3, 3)         float64  K of the cropped images
    cam_to_ref      (T, V, 4, 4)         float64  camera -> reference frame
    ego_poses       (T, 4, 4)            float64  frame t's ego pose in the reference frame
                                                  (``ego_poses[0]`` is the identity)
    timestamps_us   (T, V)               int64
    frame_index     (T,)                 int64
    scene, cameras, source, plan                  str, list[str], str (the folder), the BatchPlan
    ==============  ===================  =======  ==============================================
    """

    def __init__(
        self,
        sources: Mapping[str | Path, float] | Sequence[str | Path | tuple[str | Path, float]],
        long_side: int = DVGT_LONG_SIDE,
        crop_long: int = DVGT_CROP_LONG,
        short_sizes: Sequence[int] = DVGT_SHORT_SIZES,
        max_images: int = DVGT_MAX_IMAGES,
        patch: int = PATCH,
        image_root: str | Path | Mapping[str | Path, str | Path] | None = None,
        verify: bool = False,
    ) -> None:
        pairs = (
            list(sources.items())
            if isinstance(sources, Mapping)
            else [(s, 1.0) if isinstance(s, (str, Path)) else (s[0], s[1]) for s in sources]
        )
        if not pairs:
            raise ReaderError("DVGTBatches: no label folder given")
        bad = [(str(p), w) for p, w in pairs if not (float(w) > 0 and np.isfinite(float(w)))]
        if bad:
            raise ReaderError(f"DVGTBatches: weights must be positive numbers, got {bad}")
        if not short_sizes or any(s % patch or s < patch for s in short_sizes):
            raise ReaderError(f"DVGTBatches: short_sizes {list(short_sizes)} must be multiples of patch={patch}")
        if crop_long % patch or crop_long > long_side:
            raise ReaderError(f"DVGTBatches: crop_long {crop_long} must be a multiple of {patch} and <= {long_side}")
        if max_images < 1:
            raise ReaderError(f"DVGTBatches: max_images must be >= 1, got {max_images}")
        self.long_side, self.crop_long, self.patch = int(long_side), int(crop_long), int(patch)
        self.short_sizes = tuple(int(s) for s in short_sizes)
        self.max_images = int(max_images)
        self.sources = [str(p) for p, _ in pairs]
        total = sum(float(w) for _, w in pairs)
        self.weights = [float(w) / total for _, w in pairs]
        self.labels: list[LabelSet] = []
        self.scenes: list[dict[str, _SceneIndex]] = []
        self.views: list[int] = []
        self.skipped_scenes: dict[str, str] = {}
        for path in self.sources:
            root = image_root.get(path) if isinstance(image_root, Mapping) else image_root
            labels = LabelSet(path, image_root=root, verify=verify)
            index = {}
            for scene in labels.scenes:
                entry = self._index_scene(labels, scene)
                if isinstance(entry, str):
                    self.skipped_scenes[f"{path}:{scene}"] = entry
                else:
                    index[scene] = entry
            if not index:
                raise ReaderError(f"{path}: no scene with a complete frame; skipped: {self.skipped_scenes}")
            self.labels.append(labels)
            self.scenes.append(index)
            self.views.append(max(len(e.cameras) for e in index.values()))
        self._scene_lists = [sorted(index) for index in self.scenes]
        self._rays: OrderedDict[tuple, np.ndarray] = OrderedDict()

    def _index_scene(self, labels: LabelSet, scene: str) -> _SceneIndex | str:
        # Five columns, not cached: an index over thousands of scenes stays small (and cheap to
        # pickle to DataLoader workers).
        table = labels.scene_columns(scene, ["frame_index", "camera", "error", "width", "height"])
        frame_idx = table.column("frame_index").to_pylist()
        if not frame_idx:
            return "no rows"
        cams = table.column("camera").to_pylist()
        errors = table.column("error").to_pylist()
        widths, heights = table.column("width").to_pylist(), table.column("height").to_pylist()
        first = min(frame_idx)
        order = list(dict.fromkeys(c for f, c in zip(frame_idx, cams) if f == first))
        good: dict[int, set[str]] = {}
        sizes: dict[str, tuple[int, int]] = {}
        for f, c, e, w, h in zip(frame_idx, cams, errors, widths, heights):
            if e is None:
                good.setdefault(f, set()).add(c)
                sizes.setdefault(c, (int(w), int(h)))
        frames = tuple(f for f in sorted(good) if all(c in good[f] for c in order))
        if not frames:
            return f"no frame with every camera ({', '.join(order)}) and no error row"
        try:
            crop_size([sizes[c] for c in order], min(self.short_sizes), self.long_side, self.crop_long, self.patch)
        except ReaderError as exc:
            return str(exc)
        return _SceneIndex(tuple(order), frames, sizes)

    def plan(self, rng: np.random.Generator, epoch: int = 0, index: int = 0) -> BatchPlan:
        """Draw one batch: a folder by weight, a scene uniformly, a view count v uniformly in
        ``[2, views of the folder]`` (at most the scene's cameras), v of the scene's cameras (in its
        camera order), ``floor(max_images / v)`` consecutive frames (fewer if the scene is shorter)
        from a uniform start, and the short side uniformly from ``short_sizes`` (see :func:`crop_size`)."""
        source = int(rng.choice(len(self.sources), p=self.weights))
        scenes = self._scene_lists[source]
        scene = scenes[int(rng.integers(len(scenes)))]
        entry = self.scenes[source][scene]
        most = self.views[source]
        v = int(rng.integers(min(2, most), most + 1))
        v = min(v, len(entry.cameras))
        picked = np.sort(rng.choice(len(entry.cameras), size=v, replace=False))
        cameras = tuple(entry.cameras[i] for i in picked)
        t = min(max(1, self.max_images // v), len(entry.frames))
        start = int(rng.integers(len(entry.frames) - t + 1))
        frames = entry.frames[start : start + t]
        drawn = int(self.short_sizes[int(rng.integers(len(self.short_sizes)))])
        size = crop_size([entry.sizes[c] for c in cameras], drawn, self.long_side, self.crop_long, self.patch)
        return BatchPlan(source, scene, tuple(frames), cameras, size, drawn, epoch, index)

    def __len__(self) -> int:
        """Images in all folders (a DVGTSampler decides how many batches an epoch has)."""
        return int(sum(len(labels) for labels in self.labels))

    def __getitem__(self, plan: BatchPlan) -> dict[str, Any]:
        if not isinstance(plan, BatchPlan):
            raise TypeError(
                "DVGTBatches is indexed by BatchPlan (from DVGTSampler): "
                "DataLoader(data, sampler=DVGTSampler(data, batches=N), batch_size=None)"
            )
        labels = self.labels[plan.source]
        T, V = len(plan.frames), len(plan.cameras)
        W, H = plan.size
        # Every camera row of the batch's frames (their row groups are read anyway): the frame poses
        # follow LabelSet.frame_poses's rule without reading (and caching) the whole scene.
        frame_rows = list(labels.rows(plan.scene, frame_index=list(plan.frames)))
        poses = frame_poses_of(frame_rows)
        wanted = set(plan.cameras)
        rows = {(r["frame_index"], r["camera"]): r for r in frame_rows if r["camera"] in wanted}
        T_ref_world = inv_T(poses[plan.frames[0]])
        images = np.empty((T, V, 3, H, W), np.uint8)
        points = np.zeros((T, V, H, W, 3), np.float32)
        valid = np.zeros((T, V, H, W), bool)
        dense = np.zeros((T, V), bool)
        intrinsics = np.empty((T, V, 3, 3), np.float64)
        cam_to_ref = np.empty((T, V, 4, 4), np.float64)
        stamps = np.empty((T, V), np.int64)
        for t, f in enumerate(plan.frames):
            for v, cam in enumerate(plan.cameras):
                row = rows.get((f, cam))
                if row is None or row["error"] is not None:
                    raise ReaderError(f"{self.sources[plan.source]}: scene {plan.scene} has no image {cam} frame {f}")
                is_dense = bool(row["accepted"]) and row["depth"] is not None
                finite = geometry_finite(row)
                depth = None
                if finite:
                    depth = labels.decode_depth(row) if is_dense else labels.decode_lidar(row)
                img, depth, K, _ = fit_view(
                    labels.read_image(row),
                    depth,
                    row_K_label(row),
                    row_label_size(row),
                    (W, H),
                    self.long_side,
                    sparse=not is_dense,
                )
                images[t, v] = img.transpose(2, 0, 1)
                intrinsics[t, v] = K
                stamps[t, v] = int(row["timestamp_us"])
                dense[t, v] = is_dense
                with np.errstate(invalid="ignore", over="ignore"):
                    T_world_cam = np.asarray(row["T_world_ego"], np.float64).reshape(4, 4) @ np.asarray(
                        row["T_ego_cam"], np.float64
                    ).reshape(4, 4)
                    cam_to_ref[t, v] = T_ref_world @ T_world_cam
                if depth is None:
                    continue  # non-finite geometry: no valid point
                dist = row["distortion"]
                distortion = None if not dist else np.asarray(dist, np.float64)
                ok = depth > 0
                _points_in(points[t, v], self._ray_grid(K, distortion, W, H), depth, ok, cam_to_ref[t, v])
                valid[t, v] = ok
        ego_poses = np.stack([T_ref_world @ poses[f] for f in plan.frames])
        return {
            "images": torch.from_numpy(images),
            "points": torch.from_numpy(points),
            "valid": torch.from_numpy(valid),
            "dense": torch.from_numpy(dense),
            "intrinsics": torch.from_numpy(intrinsics),
            "cam_to_ref": torch.from_numpy(cam_to_ref),
            "ego_poses": torch.from_numpy(ego_poses),
            "timestamps_us": torch.from_numpy(stamps),
            "frame_index": torch.tensor(plan.frames, dtype=torch.int64),
            "scene": plan.scene,
            "cameras": list(plan.cameras),
            "source": self.sources[plan.source],
            "plan": plan,
        }

    _ray_grid = Clips._ray_grid


class DVGTSampler(Sampler):
    """Draws :class:`BatchPlan` s for :class:`DVGTBatches`: ``batches`` per epoch, plan ``i`` of epoch
    ``e`` from ``numpy.random.default_rng([seed, e, i])`` alone, so the plans do not depend on the
    order they are drawn in, on the DataLoader's workers or on earlier epochs.

    Call :meth:`set_epoch` before each epoch (as with ``DistributedSampler``); without it every
    epoch repeats epoch 0. ``rank`` / ``world_size`` split an epoch's plans between data-parallel
    processes (plan ``i`` goes to rank ``i % world_size``).
    """

    def __init__(self, data: DVGTBatches, batches: int, seed: int = 0, rank: int = 0, world_size: int = 1) -> None:
        if batches < 1:
            raise ValueError(f"DVGTSampler: batches must be >= 1, got {batches}")
        if not 0 <= rank < world_size:
            raise ValueError(f"DVGTSampler: rank {rank} is not in [0, world_size={world_size})")
        self.data, self.batches, self.seed = data, int(batches), int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def plan(self, index: int) -> BatchPlan:
        """Plan ``index`` of the current epoch."""
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        return self.data.plan(rng, self.epoch, int(index))

    def __iter__(self) -> Iterator[BatchPlan]:
        for i in range(self.rank, self.batches, self.world_size):
            yield self.plan(i)

    def __len__(self) -> int:
        return len(range(self.rank, self.batches, self.world_size))
