"""DDAD adapter (TRI's DGP scene-dataset JSON format; dgp itself is never imported).

Public: :class:`DdadAdapter` (registered as ``"ddad"``), :func:`parse_dgp_timestamp`,
:func:`load_point_cloud_npz`, :func:`dgp_pose`, :data:`SPLIT_IDS`, :data:`DEFAULT_CAMERAS`.

What it produces:

* Dataset JSON: ``version`` names it (a file name such as ``ddad.json`` / ``ddad_test.json``, or a
  version such as ``"1.0"`` for ``scene_dataset_v1.0.json``); by default ``ddad.json`` if present,
  else the only ``scene_dataset_v*.json`` at the root. ``split`` = ``"train"``, ``"val"``,
  ``"test"`` (``scene_splits`` ids 0, 1, 2; also ``"train_overfit"`` = 3 or the numeric id);
  default: every split present. A scene file listed in several splits appears once, under the
  first split by id.
* One :class:`~labelgen.types.Scene` per scene JSON: ``id`` = its folder (``000150``); listing
  reads only the dataset JSON, so ``num_frames``/``num_images`` are ``None`` (counting would mean
  parsing every multi-MB scene JSON). A missing scene JSON raises from :meth:`frames`.
* Frames: ``scene.samples`` in list order (time order); 2 Hz = every ``stride``-th sample
  (``stride=5`` at 10 Hz), ``Frame.index`` = sample position // stride.
* Names are matched case-insensitively (datum ``LIDAR`` vs calibration ``lidar``), as dgp does.
  Cameras: the sample's image datums among ``cameras`` (default ``camera_01, camera_05 ...
  camera_09``; whichever are present), in that order; ``Camera.name`` keeps the datum's spelling.
* Poses: datum ``pose`` = sensor -> world (``pose_WS``, ``pose_WC``); calibration ``extrinsics``
  = sensor -> vehicle (``T_vehicle_sensor``). So ``T_ego_cam = T_vehicle_cam`` and
  ``T_world_ego = pose_WC · inv(T_vehicle_cam)`` (the vehicle pose at the camera time), and LiDAR
  world points = ``pose_WS · p_S``; projection is then exactly dgp's ``inv(pose_WC) · pose_WS``.
  ``Frame.T_world_ego`` = the vehicle pose at the LiDAR time, ``pose_WS · inv(T_vehicle_lidar)``
  (DDAD's LiDAR extrinsic is the identity, so this is the LiDAR datum pose); a sample without
  LiDAR (test split) uses its first camera's vehicle pose and says so in ``Frame.warnings``.
  As in dgp, a missing or all-zero quaternion is the identity.
* Intrinsics ``fx, fy, cx, cy`` (``skew`` ignored, as dgp); distortion (OpenCV k1, k2, p1, p2, k3)
  only when the calibration carries non-zero fields (DDAD's images are undistorted: ``None``).
  Models labelgen cannot project (``fisheye``, ``k4..k6``) are an error, not silently dropped.
* Timestamps: DGP ``id.timestamp`` (RFC 3339, e.g. ``"2463-05-15T00:38:58.203752Z"``) written as
  if the 17-digit file stem were µs; the stem actually counts units of 1e-7 s (10 Hz spacing,
  year 2019), so ``timestamp_us = value // 10`` (sub-µs truncated). If a datum has no timestamp
  the file stem is used.
* Options (:class:`DdadAdapter.Options`): ``stride``, ``cameras``, ``lidar``. Data identity: the
  content of the dataset JSON, of the selected scenes' JSON files and of their calibration JSONs.
* Sensor files are read lazily: a missing ``.npz`` or image raises :class:`DatasetError` naming
  the file from ``Frame.load_points`` / ``Camera.read_bytes``; other frames and scenes go on.
"""

from __future__ import annotations

import datetime as _dt
import json
import posixpath
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, ClassVar

import numpy as np

from labelgen.adapters import Adapter, DatasetError, IdentityDigest, option, register, resolve_inside
from labelgen.geometry import inv_T, make_T, quat_to_rot, transform_points
from labelgen.types import Camera, Frame, Scene

__all__ = [
    "DdadAdapter",
    "parse_dgp_timestamp",
    "load_point_cloud_npz",
    "dgp_pose",
    "SPLIT_IDS",
    "DEFAULT_CAMERAS",
]

SPLIT_IDS: dict[str, str] = {"train": "0", "val": "1", "test": "2", "train_overfit": "3"}
_SPLIT_NAMES = {v: k for k, v in SPLIT_IDS.items()}
DEFAULT_CAMERAS = ("camera_01", "camera_05", "camera_06", "camera_07", "camera_08", "camera_09")
_RFC3339 = re.compile(r"^(\d{4})-(\d{2})-(\d{2})[Tt ](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?(Z|z|[+-]\d{2}:\d{2})?$")
_EPOCH_ORDINAL = _dt.date(1970, 1, 1).toordinal()
_DISTORTION_OK = ("k1", "k2", "p1", "p2", "k3")
_DISTORTION_BAD = ("k4", "k5", "k6")


def parse_dgp_timestamp(value: Any) -> int:
    """DGP ``id.timestamp`` -> labelgen µs (the stored "µs" count is in 1e-7 s units, so //10).

    Accepts the protobuf JSON string (RFC 3339, any fraction length, ``Z`` or offset), an integer
    count, or ``{"seconds": s, "nanos": n}``. Exact integer arithmetic (years past 2262 overflow
    numpy's datetime64[ns] and float seconds lose the last digits).
    """
    if isinstance(value, bool):
        raise ValueError(f"not a timestamp: {value!r}")
    if isinstance(value, int):
        return value // 10
    if isinstance(value, dict):
        pseudo_us = int(value.get("seconds", 0)) * 1_000_000 + int(value.get("nanos", 0)) // 1000
        return pseudo_us // 10
    if not isinstance(value, str):
        raise ValueError(f"not a timestamp: {value!r}")
    m = _RFC3339.match(value.strip())
    if not m:
        raise ValueError(f"not an RFC 3339 timestamp: {value!r}")
    y, mo, d, h, mi, s = (int(g) for g in m.groups()[:6])
    frac_us = int((m.group(7) or "").ljust(9, "0")) // 1000
    tz = m.group(8) or "Z"
    offset_s = 0
    if tz not in ("Z", "z"):
        sign = 1 if tz[0] == "+" else -1
        offset_s = sign * (int(tz[1:3]) * 3600 + int(tz[4:6]) * 60)
    days = _dt.date(y, mo, d).toordinal() - _EPOCH_ORDINAL
    pseudo_us = (days * 86400 + h * 3600 + mi * 60 + s - offset_s) * 1_000_000 + frac_us
    return pseudo_us // 10


def dgp_pose(pose: dict | None, where: str) -> np.ndarray:
    """4x4 ``T_ref_this`` of a DGP ``Pose`` (``x_ref = R(q) x + t``); zero/missing quaternion = identity."""
    if not pose:
        return np.eye(4)
    try:
        r = pose.get("rotation") or {}
        q = np.array([float(r.get(k, 0.0)) for k in ("qw", "qx", "qy", "qz")])
        tr = pose.get("translation") or {}
        t = np.array([float(tr.get(k, 0.0)) for k in ("x", "y", "z")])
    except (TypeError, ValueError, AttributeError) as e:
        raise DatasetError(f"{where}: pose must be {{rotation: {{qw,qx,qy,qz}}, translation: {{x,y,z}}}} ({e})") from e
    R = np.eye(3) if not np.any(q) else quat_to_rot(q)
    return make_T(R, t)


def load_point_cloud_npz(path: str | Path, point_format: list[str] | None = None) -> np.ndarray:
    """XYZ (N, 3) float64 of a DGP ``.npz`` point cloud (array key ``data``).

    ``data`` is either plain (N, C >= 3) with columns named by ``point_format`` (X, Y, Z found by
    name, else the first three) or a structured array with fields X, Y, Z (any case).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "data" not in z.files:
                raise DatasetError(f"{path}: npz has arrays {z.files}, expected the key 'data' (DGP point cloud)")
            data = z["data"]
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: point cloud file missing; re-extract the scene") from e
    except DatasetError:
        raise
    except Exception as e:  # zipfile/pickle/format errors: the file is not a valid npz
        raise DatasetError(f"{path}: cannot read as npz ({type(e).__name__}: {e}); re-extract the scene") from e
    if data.dtype.names:
        fields = {n.lower(): n for n in data.dtype.names}
        if not all(k in fields for k in ("x", "y", "z")):
            raise DatasetError(f"{path}: structured point cloud has fields {data.dtype.names}, needs X, Y, Z")
        return np.stack([data[fields[k]].astype(np.float64).ravel() for k in ("x", "y", "z")], axis=-1)
    if data.ndim != 2 or data.shape[1] < 3:
        raise DatasetError(f"{path}: point cloud 'data' has shape {data.shape}, expected (N, >=3) X, Y, Z, ...")
    cols = [0, 1, 2]
    if point_format:
        upper = [str(f).upper() for f in point_format]
        if all(k in upper for k in ("X", "Y", "Z")) and len(upper) == data.shape[1]:
            cols = [upper.index(k) for k in ("X", "Y", "Z")]
    return data[:, cols].astype(np.float64)


def _read_json(path: Path, what: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: {what} missing; re-extract the dataset or fix the path in the dataset JSON") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: {what} is not valid JSON ({e})") from e


def _file_reader(path: Path, what: str) -> Callable[[], bytes]:
    def read() -> bytes:
        try:
            return path.read_bytes()
        except FileNotFoundError as e:
            raise DatasetError(f"{path}: {what} missing; re-extract the scene") from e

    return read


@register
class DdadAdapter(Adapter):
    """DDAD (DGP JSON): 10 Hz samples, six 1936x1216 cameras, one 360° LiDAR in the vehicle frame.

    Args:
        root: folder with the dataset JSON (``ddad.json`` or ``scene_dataset_v*.json``) and scene folders.
        version: dataset JSON file name or version (see module docstring); default: discover.
        split: ``train``/``val``/``test``/``train_overfit`` or a split id; default: all present.
        options: :class:`DdadAdapter.Options`.
    """

    name: ClassVar[str] = "ddad"
    description: ClassVar[str] = "DDAD (TRI, DGP JSON): 10 Hz, 6 cameras 1936x1216 (CAMERA_01, 05-09), one 360° LiDAR"
    needs: ClassVar[str] = (
        "root with ddad.json or scene_dataset_v*.json, and per scene <scene>/scene_*.json, calibration/*.json, "
        "point_cloud/LIDAR/*.npz, rgb/CAMERA_0X/*"
    )

    @dataclass(frozen=True)
    class Options:
        stride: int = option(5, "keep every stride-th sample (5 = 10 Hz -> 2 Hz)", min=1)
        cameras: tuple[str, ...] = option(
            DEFAULT_CAMERAS, "camera datum names to use, in this order (case-insensitive; missing ones are skipped)"
        )
        lidar: str = option("lidar", "LiDAR datum name (case-insensitive); else the sample's first point cloud")

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Options | None = None
    ) -> None:
        super().__init__(root, version, split, options)
        self.stride: int = self.options.stride
        self.cameras: tuple[str, ...] = tuple(c.lower() for c in self.options.cameras)
        self.lidar: str = self.options.lidar.lower()
        self.dataset_json = self._find_dataset_json()
        self._scene_files: dict[str, tuple[str, str]] | None = None  # id -> (relative json path, split)
        self._calib_cache: dict[Path, dict[str, tuple[dict, np.ndarray]]] = {}

    # -- dataset JSON ------------------------------------------------------------------------

    def _find_dataset_json(self) -> Path:
        v = self.version
        if v:
            name = v if v.endswith(".json") else f"scene_dataset_v{v.removeprefix('v')}.json"
            path = resolve_inside(self.root, name, "dataset JSON")
            if not path.is_file():
                raise DatasetError(f"{path}: dataset JSON for version {v!r} not found")
            return path
        if (self.root / "ddad.json").is_file():
            return self.root / "ddad.json"
        found = sorted(self.root.glob("scene_dataset_v*.json"))
        if len(found) == 1:
            return found[0]
        if not found:
            raise DatasetError(
                f"{self.root}: no ddad.json or scene_dataset_v*.json; point --root at the DDAD folder holding it"
            )
        raise DatasetError(f"{self.root}: several dataset JSONs {[p.name for p in found]}; pick one with version=")

    def _split_ids(self, present: list[str]) -> list[str]:
        if self.split is None:
            return sorted(present, key=lambda s: (not s.isdigit(), int(s) if s.isdigit() else 0, s))
        sid = SPLIT_IDS.get(self.split.lower(), self.split)
        if sid not in present:
            names = [f"{_SPLIT_NAMES.get(s, s)} ({s})" for s in present]
            raise DatasetError(f"{self.dataset_json}: split {self.split!r} not in scene_splits; present: {names}")
        return [sid]

    def _scenes_index(self) -> dict[str, tuple[str, str]]:
        if self._scene_files is None:
            ds = _read_json(self.dataset_json, "dataset JSON")
            splits = ds.get("scene_splits") if isinstance(ds, dict) else None
            if not isinstance(splits, dict):
                raise DatasetError(f"{self.dataset_json}: no 'scene_splits' map; not a DGP SceneDataset JSON")
            out: dict[str, tuple[str, str]] = {}
            seen: set[str] = set()
            for sid in self._split_ids(list(splits)):
                for rel in (splits[sid] or {}).get("filenames", []):
                    if rel in seen:
                        continue  # listed in an earlier split
                    seen.add(rel)
                    p = PurePosixPath(rel)
                    sid_name = p.parent.as_posix() if p.parent.as_posix() not in ("", ".") else p.stem
                    if sid_name in out:
                        sid_name = f"{sid_name}_{p.stem}"
                    out[sid_name] = (rel, _SPLIT_NAMES.get(sid, sid))
            self._scene_files = out
        return self._scene_files

    def scenes(self) -> list[Scene]:
        return [Scene(sid, self.name, split) for sid, (_, split) in self._scenes_index().items()]

    def _identity_files(self, digest: IdentityDigest) -> None:
        """The dataset JSON, the selected scenes' JSONs and their calibration JSONs, by content."""
        digest.add_content(self.dataset_json)
        for rel, _ in self._scenes_index().values():
            try:
                scene_path = resolve_inside(self.root, rel, "scene JSON")
            except DatasetError:  # frames() of that scene reports it
                digest.add_value(f"scene outside the root: {rel}", rel)
                continue
            digest.add_content(scene_path)
            calib_dir = scene_path.parent / "calibration"
            for path in sorted(calib_dir.glob("*.json")) if calib_dir.is_dir() else []:
                digest.add_content(path)

    # -- calibration -------------------------------------------------------------------------

    def _calibration(self, scene_dir: Path, key: str) -> dict[str, tuple[dict, np.ndarray]]:
        """lower(name) -> (intrinsics dict, T_vehicle_sensor) of one calibration file (cached)."""
        path = resolve_inside(self.root, self._rel(scene_dir, f"calibration/{key}.json"), "calibration JSON")
        if path not in self._calib_cache:
            cal = _read_json(path, "calibration JSON")
            names, intr, extr = cal.get("names"), cal.get("intrinsics"), cal.get("extrinsics")
            if not (isinstance(names, list) and isinstance(intr, list) and isinstance(extr, list)):
                raise DatasetError(f"{path}: calibration needs parallel lists 'names', 'intrinsics', 'extrinsics'")
            if not len(names) == len(intr) == len(extr):
                raise DatasetError(
                    f"{path}: 'names' ({len(names)}), 'intrinsics' ({len(intr)}) and 'extrinsics' ({len(extr)}) "
                    "must have the same length"
                )
            self._calib_cache[path] = {
                str(n).lower(): (i or {}, dgp_pose(e, f"{path} extrinsics of {n}"))
                for n, i, e in zip(names, intr, extr, strict=True)
            }
        return self._calib_cache[path]

    @staticmethod
    def _intrinsics(intr: dict, where: str) -> tuple[np.ndarray, np.ndarray | None]:
        try:
            fx, fy, cx, cy = (float(intr.get(k, 0.0)) for k in ("fx", "fy", "cx", "cy"))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{where}: intrinsics fx, fy, cx, cy must be numbers ({e})") from e
        if fx <= 0 or fy <= 0:
            raise DatasetError(f"{where}: camera intrinsics have fx={fx}, fy={fy}; expected positive focal lengths")
        if intr.get("fisheye") or any(float(intr.get(k, 0.0) or 0.0) for k in _DISTORTION_BAD):
            raise DatasetError(
                f"{where}: fisheye / k4-k6 distortion is not supported (labelgen projects k1,k2,p1,p2,k3)"
            )
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        d = np.array([float(intr.get(k, 0.0) or 0.0) for k in _DISTORTION_OK])
        return K, (d if np.any(d) else None)

    def _rel(self, scene_dir: Path, filename: str) -> str:
        """Root-relative posix path of a file named in a scene JSON (lexically normalised)."""
        base = scene_dir.relative_to(self.root.resolve()).as_posix()
        return posixpath.normpath(posixpath.join(base, filename))

    # -- frames ------------------------------------------------------------------------------

    def frames(self, scene_id: str) -> Iterator[Frame]:
        index = self._scenes_index()
        if scene_id not in index:
            raise DatasetError(f"{self.dataset_json}: no scene {scene_id!r} in the selected split(s)")
        rel, _ = index[scene_id]
        scene_path = resolve_inside(self.root, rel, "scene JSON")
        scene = _read_json(scene_path, "scene JSON")
        scene_dir = scene_path.parent
        samples, data = scene.get("samples"), scene.get("data")
        if not isinstance(samples, list) or not isinstance(data, list):
            raise DatasetError(f"{scene_path}: scene JSON needs lists 'samples' and 'data'")
        datums = {d.get("key"): d for d in data if isinstance(d, dict)}
        for pos in range(0, len(samples), self.stride):
            yield self._frame(scene_id, pos, samples[pos], datums, scene_dir, scene_path)

    def _frame(self, scene_id: str, pos: int, sample: dict, datums: dict, scene_dir: Path, scene_path: Path) -> Frame:
        where = f"{scene_path} sample {pos}"
        calib = self._calibration(scene_dir, str(sample.get("calibration_key", "")))
        images: dict[str, dict] = {}
        clouds: dict[str, dict] = {}
        for key in sample.get("datum_keys", []):
            d = datums.get(key)
            if d is None:
                raise DatasetError(f"{where}: datum key {key} is not in the scene's 'data' list")
            name = str((d.get("id") or {}).get("name", "")).lower()
            payload = d.get("datum") or {}
            if "image" in payload:
                images[name] = d
            elif "point_cloud" in payload:
                clouds[name] = d
        # the configured LiDAR, else the sample's only/first point cloud
        lidar = clouds.get(self.lidar, next(iter(clouds.values()), None))
        cameras = [self._camera(images[c], calib, scene_dir, where) for c in self.cameras if c in images]
        warnings: list[str] = []
        if lidar is not None:
            pc = lidar["datum"]["point_cloud"]
            lidar_name = str((lidar.get("id") or {}).get("name", ""))
            pose_WS = dgp_pose(pc.get("pose"), f"{where} {lidar_name} pose")
            T_vehicle_lidar = calib.get(lidar_name.lower(), ({}, np.eye(4)))[1]
            T_world_ego: np.ndarray | None = pose_WS @ inv_T(T_vehicle_lidar)
        elif cameras:
            T_world_ego = cameras[0].T_world_ego.copy()
            warnings.append(f"no point_cloud datum: frame pose taken from camera {cameras[0].name}")
        else:
            T_world_ego = None
            warnings.append("no point_cloud datum and no selected camera: no frame pose")
        ts = sample.get("id", {}).get("timestamp")
        if ts is not None:
            t_us = self._timestamp(ts, where)
        elif lidar is not None:
            t_us = self._datum_time(lidar, "point_cloud", where)
        else:
            t_us = cameras[0].timestamp_us if cameras else 0
        return Frame(
            scene=scene_id,
            index=pos // self.stride,
            timestamp_us=t_us,
            cameras=cameras,
            load_points=self._points_loader(lidar, scene_dir, where),
            T_world_ego=T_world_ego,
            warnings=warnings,
            meta={"sample_index": pos},
        )

    @staticmethod
    def _timestamp(value: Any, where: str) -> int:
        try:
            return parse_dgp_timestamp(value)
        except ValueError as e:
            raise DatasetError(f"{where}: {e}") from e

    def _datum_time(self, d: dict, kind: str, where: str) -> int:
        ts = (d.get("id") or {}).get("timestamp")
        if ts is not None:
            return self._timestamp(ts, where)
        stem = PurePosixPath(str(d["datum"][kind].get("filename", ""))).stem
        if stem.isdigit():
            return int(stem) // 10  # file stems count 1e-7 s
        raise DatasetError(f"{where}: datum {d.get('key')} has no id.timestamp and no numeric file stem")

    def _camera(self, d: dict, calib: dict, scene_dir: Path, where: str) -> Camera:
        name = str(d["id"]["name"])
        img = d["datum"]["image"]
        if name.lower() not in calib:
            raise DatasetError(f"{where}: camera {name} has no entry in calibration names {sorted(calib)}")
        intr, T_vehicle_cam = calib[name.lower()]
        K, dist = self._intrinsics(intr, f"{where} calibration of {name}")
        rel = self._rel(scene_dir, str(img.get("filename", "")))
        path = resolve_inside(self.root, rel, "image")
        pose_WC = dgp_pose(img.get("pose"), f"{where} {name} pose")
        try:
            width, height = int(img["width"]), int(img["height"])
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{where}: image datum {name} needs integer 'width' and 'height'") from e
        return Camera(
            name=name,
            image_path=rel,
            width=width,
            height=height,
            K=K,
            T_ego_cam=T_vehicle_cam.copy(),
            T_world_ego=pose_WC @ inv_T(T_vehicle_cam),
            timestamp_us=self._datum_time(d, "image", where),
            read_bytes=_file_reader(path, "image"),
            distortion=dist,
            meta={"datum_key": d.get("key")},
        )

    def _points_loader(self, d: dict | None, scene_dir: Path, where: str) -> Callable[[], np.ndarray]:
        if d is None:

            def no_lidar() -> np.ndarray:
                raise DatasetError(f"{where}: sample has no point_cloud datum (the DDAD test split has no LiDAR)")

            return no_lidar
        pc = d["datum"]["point_cloud"]
        path = resolve_inside(self.root, self._rel(scene_dir, str(pc.get("filename", ""))), "point cloud")
        pose_WS = dgp_pose(pc.get("pose"), f"{where} {d['id'].get('name')} pose")
        fmt = pc.get("point_format")

        def load() -> np.ndarray:
            return transform_points(pose_WS, load_point_cloud_npz(path, fmt))

        return load
