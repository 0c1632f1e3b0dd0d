"""OpenScene v1.1 / NAVSIM adapter (nuPlan redistribution: log pickles + sensor blobs).

Public: :class:`OpenSceneAdapter` (registered as ``"openscene"``) with
:meth:`~OpenSceneAdapter.scenes`, :meth:`~OpenSceneAdapter.frames`, :meth:`~OpenSceneAdapter.splits`;
:data:`CAMERA_ORDER`; :func:`image_size` (width, height from a JPEG/PNG header).

Layout::

    root/meta_datas/<split>/<log>.pkl      (NAVSIM: root/navsim_logs/<split>/<log>.pkl)
    root/sensor_blobs/<split>/<log>/CAM_XX/<hex>.jpg
    root/sensor_blobs/<split>/<log>/MergedPointCloud/<hex>.pcd

What it produces:

* Pickles are read with :func:`labelgen.adapters.safe_pickle.safe_load` (numpy arrays and builtin
  containers only; a pickle naming any other global is refused, nothing in it is executed).
* Scenes: frames grouped by ``scene_token`` across all log pickles of the split (a frame without
  a token starts a new scene where ``frame_idx`` stops increasing). ``Scene.id`` = ``scene_name``
  when it is unique, else the token. Frames are already 2 Hz (OpenScene keeps every 10th nuPlan
  lidar_pc), so at the default ``rate_hz`` (2.0, :mod:`labelgen.adapters.sampling`) every pickle
  frame is a :class:`~labelgen.types.Frame`, ordered by timestamp; ``rate_hz=1`` keeps every other.
  Listing scenes reads only the pickles (cached per log, LRU of ``cache_logs`` logs); the scene
  index is cached on disk (``LABELGEN_CACHE_DIR``, default ``~/.cache/labelgen``) so that build
  workers do not re-read every pickle of the split.
* Cameras ``CAM_F0 CAM_L0 CAM_L1 CAM_L2 CAM_R0 CAM_R1 CAM_R2 CAM_B0`` (then any other key of
  ``cams`` sorted): ``K`` = ``cam_intrinsic``; ``distortion`` = nuPlan's (k1, k2, p1, p2, k3), which
  is OpenCV's order (``None`` when all zero); ``T_ego_cam = [sensor2lidar_rotation |
  sensor2lidar_translation]`` -- despite the name these are nuPlan's camera -> ego extrinsics.
  Width and height come from the image header (a few bytes read per image).
* Pose: the pickle holds one ego pose per frame, at the LiDAR timestamp
  (``ego2global_translation`` + quaternion ``ego2global_rotation`` (w, x, y, z)). Camera times and
  camera-time poses are not in the pickle (images are within +-50 ms of the LiDAR), so projection is
  static: ``Frame.T_world_ego`` and every camera's ``T_world_ego`` = that pose and ``timestamp_us`` = the frame timestamp
  (``Camera.meta["static_pose"] = True``). At 10 m/s the resulting error is at most ~0.5 m along
  the motion; the exact image times exist only in nuPlan's ``.db`` files.
* LiDAR: ``MergedPointCloud`` PCD (all five nuPlan LiDARs merged), read with
  :func:`labelgen.adapters.pcd.read_pcd`. The points are already in the EGO frame (as the NAVSIM
  maintainers state; NAVSIM never applies ``lidar2ego``), so world = ``ego2global`` @ p
  and ``lidar2ego`` is *not* applied. It is checked to be ~identity (1 mm, 1 mrad); otherwise the
  frame gets a warning in ``Frame.warnings`` because the two sources disagree. Points
  with a non-finite coordinate are dropped. ``lidar_path`` None (NAVSIM pickles) makes
  ``load_points`` raise a :class:`DatasetError` naming the frame token.

Failures stay as small as they can: an unreadable or malformed log pickle (refused global,
truncated, a frame without an integer timestamp) fails only its own scenes -- it is listed as one
scene, id = the pickle's stem, whose :meth:`~OpenSceneAdapter.frames` raises the error -- and the
other logs are labelled. Within a frame, a camera whose record is missing or invalid (``data_path``
absent or escaping the root, ``sensor2lidar_rotation`` not a rotation, ``cam_intrinsic`` not a
pinhole K with positive focal lengths, non-finite numbers) gets ``Camera.error`` (that row is an
error row); an invalid ego pose (non-unit or NaN quaternion, non-finite translation) gives
``Frame.error`` (identity placeholder pose; every row of the frame carries it). A 0-byte PCD is an
error naming the file.

Options (:class:`OpenSceneAdapter.Options`): ``cameras``, ``cache_logs``, ``rate_hz``. There is no ``sweeps``
option: OpenScene ships one merged cloud per 2 Hz frame and no intermediate sweeps. Data identity:
name, size and content sha256 of every log pickle of the split (:class:`IdentityDigest` caches the
sha256 of large files on disk by path, size and mtime, so a trainval split is hashed once).

Every metadata path is resolved inside ``sensor_blobs/<split>`` (:func:`resolve_inside`);
errors name the file (pickle, frame token, field) and the fix.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, ClassVar

import numpy as np

from labelgen.adapters import (
    Adapter,
    DatasetError,
    IdentityDigest,
    Licence,
    cache_dir,
    option,
    register,
    resolve_inside,
)
from labelgen.adapters import validate as check
from labelgen.adapters.pcd import read_pcd
from labelgen.adapters.safe_pickle import safe_load
from labelgen.adapters.sampling import rate_option, select_by_rate
from labelgen.geometry import make_T, quat_to_rot, transform_points
from labelgen.types import Camera, Frame, Scene

__all__ = ["OpenSceneAdapter", "CAMERA_ORDER", "image_size"]

log = logging.getLogger(__name__)

CAMERA_ORDER = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
META_DIRS = ("meta_datas", "navsim_logs")  # OpenScene name first, then NAVSIM's
_LIDAR2EGO_TOL_M = 1e-3
_LIDAR2EGO_TOL_RAD = 1e-3
_POSE_AGREE_TOL = 1e-3  # quaternion pose vs the 4x4 ``ego2global`` of the same frame
_INDEX_VERSION = 2  # bump when _SceneEntry or the grouping rule changes


# ------------------------------------------------------------------------------------------------
# Image size from the header (JPEG SOF marker / PNG IHDR), without decoding the image.

_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(fh: BinaryIO) -> tuple[int, int] | None:
    # Walk the marker segments after SOI; each has a 2-byte big-endian length (including itself).
    # Standalone markers (TEM, RSTn) have no length; 0xFF fill bytes may precede a marker.
    while True:
        b = fh.read(1)
        if not b:
            return None
        if b != b"\xff":
            return None
        m = fh.read(1)
        while m == b"\xff":
            m = fh.read(1)
        if not m:
            return None
        marker = m[0]
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:
            continue
        if marker in (0xD9, 0xDA):  # EOI / start of scan before any SOF: not a usable JPEG
            return None
        seg = fh.read(2)
        if len(seg) < 2:
            return None
        length = struct.unpack(">H", seg)[0]
        if marker in _SOF_MARKERS:
            sof = fh.read(5)
            if len(sof) < 5:
                return None
            height, width = struct.unpack(">HH", sof[1:5])
            return width, height
        fh.seek(length - 2, os.SEEK_CUR)


def image_size(path: str | Path) -> tuple[int, int] | None:
    """(width, height) of a JPEG or PNG from its header; None when unreadable or not JPEG/PNG."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(2)
            if head == b"\xff\xd8":
                size = _jpeg_size(fh)
            elif head == b"\x89P":
                rest = fh.read(22)  # 8-byte signature, then the IHDR chunk: length, type, width, height
                if len(rest) < 22 or rest[2:6] != b"\r\n\x1a\n" or rest[10:14] != b"IHDR":
                    return None
                size = struct.unpack(">II", rest[14:22])
            else:
                return None
    except OSError:
        return None
    if size is None or size[0] <= 0 or size[1] <= 0:
        return None
    return int(size[0]), int(size[1])


# ------------------------------------------------------------------------------------------------


@dataclass
class _SceneEntry:
    id: str
    token: str
    name: str | None
    members: list[tuple[int, int]] = field(default_factory=list)  # (log index, position in its list)
    timestamps: list[int] = field(default_factory=list)
    images: list[int] = field(default_factory=list)  # selected cameras per member
    error: str | None = None  # an unreadable log pickle: the pseudo-scene standing for its scenes


def _no_image() -> bytes:
    raise DatasetError("camera has an error: its image is not read")


def _rotation_angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


@register
class OpenSceneAdapter(Adapter):
    """OpenScene v1.1 / NAVSIM logs: 2 Hz frames, 8 distorted cameras, merged LiDAR in the ego frame.

    Args:
        root: the ``openscene-v1.1`` folder (contains ``meta_datas/`` or ``navsim_logs/`` and
            ``sensor_blobs/``).
        version: unused (the layout is v1.1's; kept for the common adapter signature).
        split: split folder name (``mini``, ``trainval``, ``test``, ...); default: the only split
            present, else an error listing them.
        options: :class:`OpenSceneAdapter.Options`.
    """

    name: ClassVar[str] = "openscene"
    description: ClassVar[str] = "OpenScene v1.1 / NAVSIM (nuPlan): 2 Hz log pickles, 8 cameras, merged LiDAR (PCD)"
    needs: ClassVar[str] = (
        "openscene-v1.1 root with meta_datas/<split>/*.pkl (or navsim_logs/<split>) and sensor_blobs/<split>/"
    )
    # OpenScene redistributes nuPlan's sensor data and logs, which stay under nuPlan's own terms.
    licence: ClassVar[Licence] = Licence(
        name="nuPlan Dataset License",
        hf_id="other",
        url="https://motional-nuplan.s3-ap-northeast-1.amazonaws.com/LICENSE",
        data="nuPlan (Motional), as redistributed by OpenScene / NAVSIM",
        terms="nuplan-dataset-license",
    )

    @dataclass(frozen=True)
    class Options:
        cameras: tuple[str, ...] | None = option(
            None, "cameras to use, e.g. CAM_F0,CAM_B0 (default: all in the pickle)"
        )
        cache_logs: int = option(8, "parsed log pickles kept in memory (LRU)", min=1)
        rate_hz: float = rate_option("the pickle frames are 2 Hz already, which 2.0 all keeps")

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Options | None = None
    ) -> None:
        super().__init__(root, version, split, options)
        available = self.splits()
        if not available:
            raise DatasetError(
                f"{self.root}: no log pickles found in {' or '.join(d + '/<split>/*.pkl' for d in META_DIRS)}; "
                "is --root the openscene-v1.1 folder (the one containing meta_datas/ and sensor_blobs/)?"
            )
        if split is None:
            if len(available) > 1:
                raise DatasetError(
                    f"{self.root}: several splits present ({', '.join(available)}); choose one with split=<name>"
                )
            split = next(iter(available))
        elif split not in available:
            raise DatasetError(f"{self.root}: split {split!r} has no log pickles; present: {', '.join(available)}")
        self.split: str = split
        self.meta_dir: Path = available[split]
        self.blobs: Path = self.root / "sensor_blobs" / split
        if not self.blobs.is_dir():
            raise DatasetError(
                f"{self.blobs} not found: the sensor blobs of split {split!r} are missing (download them next to "
                f"{self.meta_dir.relative_to(self.root)})"
            )
        self.cameras: tuple[str, ...] | None = self.options.cameras
        self.cache_logs: int = self.options.cache_logs
        self.rate_hz: float = self.options.rate_hz
        self.log_paths: list[Path] = sorted(self.meta_dir.glob("*.pkl"))
        self._cache: OrderedDict[int, list[dict]] = OrderedDict()
        self._scenes: dict[str, _SceneEntry] | None = None
        self._sizes: dict[tuple[int, str], tuple[int, int]] = {}
        self._warned: set[tuple[int, str]] = set()

    def splits(self) -> dict[str, Path]:
        """Split name -> metadata folder, for every ``meta_datas|navsim_logs/<split>`` holding a ``.pkl``."""
        out: dict[str, Path] = {}
        for meta in META_DIRS:
            base = self.root / meta
            if not base.is_dir():
                continue
            for d in sorted(p for p in base.iterdir() if p.is_dir()):
                if d.name not in out and any(d.glob("*.pkl")):
                    out[d.name] = d
        return out

    # --------------------------------------------------------------------------------------------
    # Pickles and the scene index

    def _log(self, i: int) -> list[dict]:
        """Frame dicts of log ``i`` (LRU-cached); checks the top-level structure."""
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        path = self.log_paths[i]
        infos = safe_load(path)
        if not isinstance(infos, list) or not all(isinstance(f, dict) for f in infos):
            raise DatasetError(
                f"{path}: expected a pickled list of frame dicts (OpenScene meta_datas), got {type(infos).__name__}"
            )
        self._cache[i] = infos
        while len(self._cache) > self.cache_logs:
            self._cache.popitem(last=False)
        return infos

    def _index_cache_path(self) -> Path:
        """Where the scene index of this split is cached (``LABELGEN_CACHE_DIR``, default
        ``~/.cache/labelgen``), keyed by every log pickle's name, size and mtime and the camera set."""
        stamp = [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in self.log_paths]
        key = json.dumps(
            {"v": _INDEX_VERSION, "dir": str(self.meta_dir.resolve()), "logs": stamp, "cameras": self.cameras},
            sort_keys=True,
        )
        return cache_dir() / f"openscene-index-{hashlib.sha256(key.encode()).hexdigest()[:24]}.json"

    def _index(self) -> dict[str, _SceneEntry]:
        """Scene id -> entry. Building it reads every log pickle of the split, which on trainval
        takes minutes, and every build worker process needs it: so it is cached on disk and
        rebuilt only when a pickle changes."""
        if self._scenes is not None:
            return self._scenes
        cache = self._index_cache_path()
        try:
            data = json.loads(cache.read_text())
            self._scenes = {
                e["id"]: _SceneEntry(
                    id=e["id"],
                    token=e["token"],
                    name=e["name"],
                    members=[tuple(m) for m in e["members"]],
                    timestamps=e["timestamps"],
                    images=e["images"],
                    error=e["error"],
                )
                for e in data
            }
            return self._scenes
        except (OSError, ValueError, KeyError, TypeError):
            pass  # no cache yet (or unreadable): build it
        scenes = self._build_index()
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_name(f".{cache.name}.tmp-{os.getpid()}")
            tmp.write_text(json.dumps([e.__dict__ for e in scenes.values()]))
            os.replace(tmp, cache)
        except OSError as exc:  # a read-only home is not an error: the index is just not cached
            log.info("openscene: scene index not cached (%s)", exc)
        self._scenes = scenes
        return scenes

    def _build_index(self) -> dict[str, _SceneEntry]:
        by_token: dict[str, _SceneEntry] = {}
        broken: list[_SceneEntry] = []
        for li, path in enumerate(self.log_paths):
            try:  # one unreadable log fails only its own scenes (one pseudo-scene per log, listed)
                rows = self._log_rows(li, path)
            except DatasetError as exc:
                broken.append(_SceneEntry(id=path.stem, token=path.stem, name=None, error=str(exc)))
                continue
            for token, name, pos, timestamp, images in rows:
                entry = by_token.get(token)
                if entry is None:
                    entry = by_token[token] = _SceneEntry(id=token, token=token, name=name)
                entry.members.append((li, pos))
                entry.timestamps.append(timestamp)
                entry.images.append(images)
        names: dict[str, int] = {}
        for e in by_token.values():
            if e.name:
                names[e.name] = names.get(e.name, 0) + 1
        scenes: dict[str, _SceneEntry] = {}
        for e in by_token.values():
            e.id = e.name if e.name and names[e.name] == 1 and e.name not in by_token else e.token
            order = np.argsort(np.asarray(e.timestamps), kind="stable")
            e.members = [e.members[k] for k in order]
            e.timestamps = [e.timestamps[k] for k in order]
            e.images = [e.images[k] for k in order]
            if e.id in scenes:  # cannot happen with unique tokens; never overwrite a scene silently
                raise DatasetError(f"{self.meta_dir}: two scenes would get the id {e.id!r}; fix the log pickles")
            scenes[e.id] = e
        for e in broken:
            if e.id in scenes:
                e.id = f"{e.id}.pkl"
            scenes[e.id] = e
        return scenes

    def _log_rows(self, li: int, path: Path) -> list[tuple[str, str | None, int, int, int]]:
        """``(scene token, scene name, position, timestamp, selected cameras)`` of every frame of log
        ``li``; a :class:`DatasetError` naming the pickle when it is unreadable or malformed."""
        infos = self._log(li)
        rows = []
        prev_idx: int | None = None
        run = 0
        for pos, info in enumerate(infos):
            token = info.get("scene_token")
            fidx = info.get("frame_idx")
            try:
                fidx = None if fidx is None else int(fidx)
                timestamp = int(info["timestamp"])
            except (KeyError, TypeError, ValueError):
                raise DatasetError(
                    f"{path}: frame {pos} (token {info.get('token')!r}) has no integer 'timestamp' (or a "
                    "non-integer 'frame_idx')"
                ) from None
            if not token:
                # No token: a scene ends where frame_idx stops increasing.
                if prev_idx is None or fidx is None or fidx <= prev_idx:
                    run += 1
                token = f"{path.stem}#{run}"
            prev_idx = fidx
            name = info.get("scene_name")
            cams = info.get("cams")
            images = len(self._camera_names(cams)) if isinstance(cams, dict) else 0
            rows.append((str(token), str(name) if name else None, pos, timestamp, images))
        return rows

    def _kept(self, entry: _SceneEntry) -> list[int]:
        """Positions (in the entry's time-ordered members) kept at ``rate_hz``."""
        return select_by_rate(entry.timestamps, self.rate_hz)

    def _camera_names(self, cams: dict) -> list[str]:
        present = [c for c in CAMERA_ORDER if c in cams] + sorted(set(cams) - set(CAMERA_ORDER))
        if self.cameras is not None:
            present = [c for c in present if c in self.cameras]
        return present

    def _identity_files(self, digest: IdentityDigest) -> None:
        """Every log pickle of the split: name, size and content sha256 (cached on disk by the digest)."""
        for path in self.log_paths:
            digest.add_listing(path)
            digest.add_content(path)

    # --------------------------------------------------------------------------------------------
    # Public API

    def scenes(self) -> list[Scene]:
        """Scenes of the split in log order (reads the log pickles only, never sensor data); an
        unreadable log pickle is one scene (id = the pickle's stem) whose :meth:`frames` raises."""
        out = []
        for e in self._index().values():
            if e.error is not None:
                out.append(Scene(id=e.id, dataset=self.name, split=self.split))
                continue
            kept = self._kept(e)
            out.append(
                Scene(
                    id=e.id,
                    dataset=self.name,
                    split=self.split,
                    num_frames=len(kept),
                    num_images=sum(e.images[k] for k in kept),
                    skipped_frames=len(e.members) - len(kept),
                )
            )
        return out

    def frames(self, scene_id: str) -> Iterator[Frame]:
        """The pickle frames of ``scene_id`` (already 2 Hz; ``rate_hz`` applies to them), in timestamp order."""
        scenes = self._index()
        if scene_id not in scenes:
            known = list(scenes)
            raise DatasetError(
                f"{self.meta_dir}: no scene {scene_id!r} in split {self.split!r} (scene ids are scene_name or "
                f"scene_token; {len(known)} scenes, e.g. {', '.join(known[:5])})"
            )
        entry = scenes[scene_id]
        if entry.error is not None:
            raise DatasetError(f"{entry.error} (all scenes of this log pickle fail; the other logs are labelled)")
        for index, k in enumerate(self._kept(entry)):
            li, pos = entry.members[k]
            yield self._frame(scene_id, index, li, pos)

    # --------------------------------------------------------------------------------------------
    # One frame

    def _frame(self, scene_id: str, index: int, li: int, pos: int) -> Frame:
        pkl = self.log_paths[li]
        info = self._log(li)[pos]
        token = str(info.get("token", f"#{pos}"))
        where = f"{pkl}: frame {token}"

        def arr(key: str, shape: tuple[int, ...], source: dict | None = None, what: str = "") -> np.ndarray:
            src = info if source is None else source
            if key not in src or src[key] is None:
                raise DatasetError(f"{where}{what} lacks {key!r}; the pickle is not OpenScene v1.1 metadata")
            try:
                a = np.asarray(src[key], dtype=np.float64)
            except (TypeError, ValueError):
                a = None
            if a is None or a.size != int(np.prod(shape)) or not np.all(np.isfinite(a)):
                raise DatasetError(
                    f"{where}{what}: {key!r} must be {'x'.join(map(str, shape))} finite numbers, got {src[key]!r}"
                )
            return a.reshape(shape)

        warnings: list[str] = []
        timestamp = int(info["timestamp"])
        frame_error = None
        try:  # an invalid ego pose is this frame's error (identity placeholder), not the scene's
            if "ego2global_translation" in info or "ego2global_rotation" in info:
                R = check.quat_rotation(arr("ego2global_rotation", (4,)), where, "ego2global_rotation (w, x, y, z)")
                T_world_ego = make_T(R, arr("ego2global_translation", (3,)))
                if info.get("ego2global") is not None:
                    M = arr("ego2global", (4, 4))
                    if np.abs(M - T_world_ego).max() > _POSE_AGREE_TOL:
                        warnings.append(
                            "ego2global (4x4) disagrees with ego2global_translation/rotation; the quaternion pose is used"
                        )
            else:
                T_world_ego = check.rigid(arr("ego2global", (4, 4)), where, "ego2global")  # only the matrix form
        except DatasetError as exc:
            T_world_ego, frame_error = np.eye(4), str(exc)
        try:
            warnings += self._check_lidar2ego(info, arr)
        except DatasetError as exc:  # lidar2ego is only checked, never applied
            warnings.append(f"lidar2ego is malformed and ignored ({exc})")

        cams = info.get("cams")
        if not isinstance(cams, dict):
            raise DatasetError(f"{where} lacks the 'cams' dict; the pickle is not OpenScene v1.1 metadata")
        cameras = [
            self._camera(li, name, cams[name], token, timestamp, T_world_ego, arr, frame_error)
            for name in self._camera_names(cams)
        ]
        if len(cameras) < len(CAMERA_ORDER) and self.cameras is None:
            warnings.append(f"only {len(cameras)} of the 8 OpenScene cameras in 'cams'")

        for w in warnings:
            if (li, w) not in self._warned:
                self._warned.add((li, w))
                log.warning("%s: %s (first frame: %s)", pkl, w, token)

        lidar_rel = info.get("lidar_path")
        meta = {
            "token": token,
            "log_name": info.get("log_name", pkl.stem),
            "scene_token": info.get("scene_token"),
            "frame_idx": info.get("frame_idx"),
            "map_location": info.get("map_location"),
            "lidar_path": lidar_rel,
            "pickle": str(pkl),
        }
        return Frame(
            scene=scene_id,
            index=index,
            timestamp_us=timestamp,
            cameras=cameras,
            load_points=self._points_loader(lidar_rel, T_world_ego, where),
            T_world_ego=T_world_ego.copy(),
            warnings=warnings,
            meta=meta,
            error=frame_error,
        )

    def _check_lidar2ego(self, info: dict, arr: Callable[..., np.ndarray]) -> list[str]:
        """Warnings when ``lidar2ego`` is not ~identity (points are taken as ego-frame regardless)."""
        if info.get("lidar2ego") is not None:
            T = arr("lidar2ego", (4, 4))
        elif info.get("lidar2ego_translation") is not None and info.get("lidar2ego_rotation") is not None:
            T = make_T(quat_to_rot(arr("lidar2ego_rotation", (4,))), arr("lidar2ego_translation", (3,)))
        else:
            return []
        dt = float(np.linalg.norm(T[:3, 3]))
        da = _rotation_angle(T[:3, :3])
        if dt > _LIDAR2EGO_TOL_M or da > _LIDAR2EGO_TOL_RAD:
            return [
                f"lidar2ego is not identity (|t| = {dt:.3f} m, angle = {np.rad2deg(da):.3f} deg); MergedPointCloud "
                "points are taken as ego-frame (as NAVSIM does) and lidar2ego is NOT applied"
            ]
        return []

    def _camera(
        self,
        li: int,
        name: str,
        rec: Any,
        token: str,
        timestamp: int,
        T_world_ego: np.ndarray,
        arr: Callable[..., np.ndarray],
        frame_error: str | None = None,
    ) -> Camera:
        """One camera of a frame; any problem with its record (missing or invalid calibration, a bad
        ``data_path``) is ``Camera.error`` naming the pickle, frame and field: that row is an error
        row, the other cameras of the frame are labelled."""
        pkl = self.log_paths[li]
        what = f" camera {name}"
        image_path = f"{pkl.relative_to(self.root).as_posix()}#{token}/{name}"  # until data_path is known
        width = height = 0
        K, T_ego_cam, dist, path = np.eye(3), np.eye(4), None, None
        error = frame_error
        try:
            if not isinstance(rec, dict):
                raise DatasetError(f"{pkl}: frame {token} camera {name}: expected a dict, got {type(rec).__name__}")
            rel = rec.get("data_path")
            if not isinstance(rel, str) or not rel:
                raise DatasetError(f"{pkl}: frame {token}{what} has no 'data_path'")
            image_path = rel
            path = resolve_inside(self.blobs, rel, f"{name} image")
            image_path = os.path.relpath(path, self.root.resolve()).replace(os.sep, "/")
            where = f"{pkl}: frame {token}{what}"
            R = check.rotation(arr("sensor2lidar_rotation", (3, 3), rec, what), where, "sensor2lidar_rotation")
            T_ego_cam = make_T(R, arr("sensor2lidar_translation", (3,), rec, what))
            K = check.intrinsics(arr("cam_intrinsic", (3, 3), rec, what), where, "cam_intrinsic")
            dist = arr("distortion", (5,), rec, what) if rec.get("distortion") is not None else None
            if dist is not None and not np.any(dist):
                dist = None
        except DatasetError as exc:
            error = error or f"{exc}"
        if path is not None:
            size = image_size(path)
            if size is None:
                # Missing/corrupt image: read_bytes (or decoding) reports it per image; keep the
                # camera's size from another frame of this log so the row still has sane geometry.
                size = self._sizes.get((li, name), (0, 0))
            else:
                self._sizes[(li, name)] = size
            width, height = size
        return Camera(
            name=name,
            image_path=image_path,
            width=width,
            height=height,
            K=K,
            T_ego_cam=T_ego_cam,
            T_world_ego=T_world_ego,
            timestamp_us=timestamp,
            read_bytes=self._bytes_reader(path, token) if path is not None else _no_image,
            distortion=dist,
            meta={"static_pose": True, "frame_token": token},
            error=error,
        )

    def _bytes_reader(self, path: Path, token: str) -> Callable[[], bytes]:
        split = self.split

        def read() -> bytes:
            try:
                return path.read_bytes()
            except OSError as exc:
                raise DatasetError(
                    f"{path}: cannot read image of frame {token} ({exc.strerror or exc}); download the sensor_blobs "
                    f"of split {split!r} (camera archives) into {path.parents[2]}"
                ) from exc

        return read

    def _points_loader(self, lidar_rel: Any, T_world_ego: np.ndarray, where: str) -> Callable[[], np.ndarray]:
        blobs, split = self.blobs, self.split

        def load() -> np.ndarray:
            if lidar_rel is None:
                raise DatasetError(
                    f"{where} has lidar_path None: no LiDAR sweep for this frame (nuPlan lacks the file), so its "
                    "images cannot be labelled; nothing to fix unless you have the nuPlan sensor data"
                )
            if not isinstance(lidar_rel, str):
                raise DatasetError(f"{where}: lidar_path must be a string, got {lidar_rel!r}")
            path = resolve_inside(blobs, lidar_rel, "LiDAR")
            if not path.is_file():
                raise DatasetError(
                    f"{path}: LiDAR file not found ({where}); download the sensor_blobs of split {split!r} "
                    "(lidar archives)"
                )
            check.require_nonempty(path, f"LiDAR file ({where})", f"download the sensor_blobs of split {split!r} again")
            cols = read_pcd(path)
            missing = [k for k in ("x", "y", "z") if k not in cols]
            if missing:
                raise DatasetError(f"{path}: PCD has no field(s) {missing} (FIELDS: {' '.join(cols)})")
            P = np.column_stack([cols["x"], cols["y"], cols["z"]]).astype(np.float64)
            P = check.finite_points(P)  # PCL marks invalid returns with NaN
            return transform_points(T_world_ego, P)

        return load
