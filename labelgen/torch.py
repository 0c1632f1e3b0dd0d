"""The shards as a PyTorch dataset of DVGT clips (T consecutive 2 Hz frames x N cameras of one scene).

Public: :class:`Clips`, :func:`scale_intrinsics`, :func:`resize_depth_nearest`, :func:`resize_sparse_depth`.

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
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labelgen.errors import require_extra

try:
    import torch
    from torch.utils.data import Dataset
except ImportError:  # without torch: a MissingExtraError naming labelgen[torch]
    require_extra("torch", "torch", "labelgen.torch (the PyTorch datasets of a build)")
    raise

from labelgen.geometry import inv_T, pixel_rays
from labelgen.reader import LabelSet, ReaderError, geometry_finite, row_K_label, row_label_size
from labelgen.resample import resample_sparse

__all__ = ["Clips", "scale_intrinsics", "resize_depth_nearest", "resize_sparse_depth"]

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
