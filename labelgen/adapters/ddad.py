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
* Frames: ``scene.samples`` in list order (time order), subsampled by time with ``rate_hz``
  (default 2.0: every 5th sample at 10 Hz, every sample of a 1 Hz scene; see
  :mod:`labelgen.adapters.sampling`), ``Frame.index`` = 0, 1, 2, ...; with the legacy ``stride``
  option every ``stride``-th sample, ``Frame.index`` = sample position // stride.
  ``Scene.skipped_frames`` is ``None`` (the scene JSON is not parsed to list scenes);
  :meth:`DdadAdapter.skipped_frames` counts them from the scene JSON.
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
  Protobuf JSON omits defaults: a missing ``pose`` or ``rotation`` is the identity. A given
  quaternion must be a unit quaternion and every number finite (:func:`dgp_pose`,
  :mod:`labelgen.adapters.validate`).
* Invalid geometry is an error where it belongs: a camera whose calibration entry (intrinsics
  with fx, fy > 0, unit-quaternion extrinsic), datum pose or image path is missing or invalid gets
  ``Camera.error`` naming the scene/calibration JSON and record (its row is an error row, the other
  cameras are labelled); an invalid LiDAR extrinsic or datum pose gives ``Frame.error`` (identity
  placeholder pose, every row of the frame carries it). LiDAR entries' all-zero intrinsics are
  never validated. A 0-byte ``.npz`` is an error naming it; non-finite points are dropped.
* Intrinsics ``fx, fy, cx, cy`` (``skew`` ignored, as dgp); distortion (OpenCV k1, k2, p1, p2, k3)
  only when the calibration carries non-zero fields (DDAD's images are undistorted: ``None``).
  Models labelgen cannot project (``fisheye``, ``k4..k6``) are an error, not silently dropped.
* Timestamps: DGP ``id.timestamp`` (RFC 3339, e.g. ``"2463-05-15T00:38:58.203752Z"``) written as
  if the 17-digit file stem were µs; the stem actually counts units of 1e-7 s (10 Hz spacing,
  year 2019), so ``timestamp_us = value // 10`` (sub-µs truncated). If a datum has no timestamp
  the file stem is used.
* Options (:class:`DdadAdapter.Options`): ``stride``, ``cameras``, ``lidar``, ``rate_hz`` (``stride`` and
  ``rate_hz`` exclude each other). Two scene files giving the same scene id are an error. Data identity: the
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

from labelgen.adapters import Adapter, DatasetError, IdentityDigest, Licence, option, register, resolve_inside
from labelgen.adapters import validate as check
from labelgen.adapters.sampling import rate_option, select_by_rate, stride_option
from labelgen.geometry import inv_T, make_T, transform_points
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
    """4x4 ``T_ref_this`` of a DGP ``Pose`` (``x_ref = R(q) x + t``), validated.

    Protobuf JSON omits default values, so a missing ``pose``, a missing/empty ``rotation`` or
    ``translation`` and a missing component (``qx``...) are the protobuf defaults: identity pose,
    identity rotation, zero translation, 0. A ``rotation`` that is given must be a unit quaternion
    (within :data:`labelgen.adapters.validate.QUATERNION_NORM_TOL`; an explicit all-zero or NaN one
    is an error) and every number finite: else a :class:`~labelgen.adapters.validate.GeometryError`
    naming ``where``."""
    if not pose:
        return np.eye(4)
    try:
        r = pose.get("rotation") or {}
        q = np.array([float(r.get(k, 0.0)) for k in ("qw", "qx", "qy", "qz")])
        tr = pose.get("translation") or {}
        t = np.array([float(tr.get(k, 0.0)) for k in ("x", "y", "z")])
    except (TypeError, ValueError, AttributeError) as e:
        raise DatasetError(f"{where}: pose must be {{rotation: {{qw,qx,qy,qz}}, translation: {{x,y,z}}}} ({e})") from e
    R = np.eye(3) if not r else check.quat_rotation(q, where, "pose rotation (qw, qx, qy, qz)")
    return make_T(R, check.translation(t, where, "pose translation"))


def load_point_cloud_npz(path: str | Path, point_format: list[str] | None = None) -> np.ndarray:
    """XYZ (N, 3) float64 of a DGP ``.npz`` point cloud (array key ``data``).

    ``data`` is either plain (N, C >= 3) with columns named by ``point_format`` (X, Y, Z found by
    name, else the first three) or a structured array with fields X, Y, Z (any case).
    """
    path = Path(path)
    check.require_nonempty(path, "point cloud file", "re-extract the scene")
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
        return check.finite_points(
            np.stack([data[fields[k]].astype(np.float64).ravel() for k in ("x", "y", "z")], axis=-1)
        )
    if data.ndim != 2 or data.shape[1] < 3:
        raise DatasetError(f"{path}: point cloud 'data' has shape {data.shape}, expected (N, >=3) X, Y, Z, ...")
    cols = [0, 1, 2]
    if point_format:
        upper = [str(f).upper() for f in point_format]
        if all(k in upper for k in ("X", "Y", "Z")) and len(upper) == data.shape[1]:
            cols = [upper.index(k) for k in ("X", "Y", "Z")]
    return check.finite_points(data[:, cols].astype(np.float64))


def _read_json(path: Path, what: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: {what} missing; re-extract the dataset or fix the path in the dataset JSON") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: {what} is not valid JSON ({e})") from e


def _no_bytes() -> bytes:
    raise DatasetError("camera has an error: its image is not read")


def _no_points() -> np.ndarray:
    raise DatasetError("frame has an error: its LiDAR is not read")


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
    licence: ClassVar[Licence] = Licence(
        name="CC BY-NC-SA 4.0",
        hf_id="cc-by-nc-sa-4.0",
        url="https://github.com/TRI-ML/DDAD#license",
        data="DDAD (Dense Depth for Autonomous Driving, Toyota Research Institute)",
    )

    @dataclass(frozen=True)
    class Options:
        stride: int | None = stride_option("every stride-th sample; 5 = 10 Hz -> 2 Hz")
        cameras: tuple[str, ...] = option(
            DEFAULT_CAMERAS, "camera datum names to use, in this order (case-insensitive; missing ones are skipped)"
        )
        lidar: str = option("lidar", "LiDAR datum name (case-insensitive); else the sample's first point cloud")
        rate_hz: float = rate_option("on 10 Hz samples 2.0 keeps every 5th")

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Options | None = None
    ) -> None:
        super().__init__(root, version, split, options)
        self.stride: int | None = self.options.stride
        self.rate_hz: float = self.options.rate_hz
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
                    if posixpath.normpath(str(rel)) in seen:
                        continue  # listed before (in an earlier split, or spelled differently)
                    seen.add(posixpath.normpath(str(rel)))
                    p = PurePosixPath(posixpath.normpath(str(rel)))
                    sid_name = p.parent.as_posix() if p.parent.as_posix() not in ("", ".") else p.stem
                    if sid_name in out:
                        sid_name = f"{sid_name}_{p.stem}"
                    if sid_name in out:
                        raise DatasetError(
                            f"{self.dataset_json}: scene_splits list {out[sid_name][0]!r} and {rel!r}, which both "
                            f"give the scene id {sid_name!r}; scene ids must be unique: fix the dataset JSON"
                        )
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

    def _calibration(self, scene_dir: Path, key: str) -> dict[str, tuple[dict, np.ndarray | str, Path]]:
        """lower(name) -> (intrinsics dict, T_vehicle_sensor, calibration file) of one calibration file
        (cached); an invalid extrinsic is kept as its error message (the sensor's rows carry it)."""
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
                str(n).lower(): (i or {}, self._extrinsic(e, f"{path}: extrinsics of {n}"), path)
                for n, i, e in zip(names, intr, extr, strict=True)
            }
        return self._calib_cache[path]

    @staticmethod
    def _extrinsic(pose: dict | None, where: str) -> np.ndarray | str:
        try:
            return dgp_pose(pose, where)
        except DatasetError as exc:
            return str(exc)

    @staticmethod
    def _intrinsics(intr: dict, where: str) -> tuple[np.ndarray, np.ndarray | None]:
        """K and distortion of a *camera* calibration entry (validated: finite, positive focal
        lengths); LiDAR entries carry all-zero intrinsics and are never passed here."""
        try:
            fx, fy, cx, cy = (float(intr.get(k, 0.0)) for k in ("fx", "fy", "cx", "cy"))
            d = np.array([float(intr.get(k, 0.0) or 0.0) for k in _DISTORTION_OK])
            bad = any(float(intr.get(k, 0.0) or 0.0) for k in _DISTORTION_BAD)
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{where}: intrinsics fx, fy, cx, cy (and distortion) must be numbers ({e})") from e
        K = check.intrinsics([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], where, "camera intrinsics")
        if intr.get("fisheye") or bad:
            raise DatasetError(
                f"{where}: fisheye / k4-k6 distortion is not supported (labelgen projects k1,k2,p1,p2,k3)"
            )
        d = check.distortion(d, where, what="distortion k1, k2, p1, p2, k3")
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
        for index, pos in self._selected(samples, datums, scene_path):
            yield self._frame(scene_id, index, pos, samples[pos], datums, scene_dir, scene_path)

    def _selected(self, samples: list, datums: dict, scene_path: Path) -> list[tuple[int, int]]:
        """``(frame index, sample position)`` of the kept samples: by ``rate_hz`` on the sample
        timestamps (index 0, 1, 2, ...), or every ``stride``-th sample (index ``pos // stride``)."""
        if self.stride is not None:
            return [(pos // self.stride, pos) for pos in range(0, len(samples), self.stride)]
        times = [self._sample_time(s, datums, f"{scene_path} sample {pos}") for pos, s in enumerate(samples)]
        return list(enumerate(select_by_rate(times, self.rate_hz)))

    def skipped_frames(self, scene_id: str) -> int:
        """Native samples of ``scene_id`` that the subsampling leaves out (parses the scene JSON, which
        :meth:`scenes` does not, so ``Scene.skipped_frames`` is ``None`` for DDAD)."""
        index = self._scenes_index()
        if scene_id not in index:
            raise DatasetError(f"{self.dataset_json}: no scene {scene_id!r} in the selected split(s)")
        scene_path = resolve_inside(self.root, index[scene_id][0], "scene JSON")
        scene = _read_json(scene_path, "scene JSON")
        samples, data = scene.get("samples"), scene.get("data")
        if not isinstance(samples, list) or not isinstance(data, list):
            raise DatasetError(f"{scene_path}: scene JSON needs lists 'samples' and 'data'")
        datums = {d.get("key"): d for d in data if isinstance(d, dict)}
        return len(samples) - len(self._selected(samples, datums, scene_path))

    def _sample_time(self, sample: dict, datums: dict, where: str) -> int:
        """A sample's timestamp: its ``id.timestamp``, else its point cloud's, else its first image's."""
        ts = (sample.get("id") or {}).get("timestamp")
        if ts is not None:
            return self._timestamp(ts, where)
        found = [datums.get(k) or {} for k in sample.get("datum_keys", [])]
        for kind in ("point_cloud", "image"):
            for d in found:
                if kind in (d.get("datum") or {}):
                    return self._datum_time(d, kind, where)
        raise DatasetError(f"{where}: sample has no id.timestamp and no datum to take a time from")

    def _frame(
        self, scene_id: str, index: int, pos: int, sample: dict, datums: dict, scene_dir: Path, scene_path: Path
    ) -> Frame:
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
        error = None
        T_world_ego: np.ndarray | None = None
        posed = [c for c in cameras if c.error is None]
        if lidar is not None:
            pc = lidar["datum"]["point_cloud"]
            lidar_name = str((lidar.get("id") or {}).get("name", ""))
            T_vehicle_lidar = calib.get(lidar_name.lower(), ({}, np.eye(4), None))[1]
            try:
                if isinstance(T_vehicle_lidar, str):
                    raise DatasetError(T_vehicle_lidar)
                pose_WS = dgp_pose(pc.get("pose"), f"{where}: {lidar_name} datum pose")
                T_world_ego = pose_WS @ inv_T(T_vehicle_lidar)
            except DatasetError as exc:
                error = str(exc)
        elif posed:
            T_world_ego = posed[0].T_world_ego.copy()
            warnings.append(f"no point_cloud datum: frame pose taken from camera {posed[0].name}")
        else:
            warnings.append("no point_cloud datum and no valid selected camera: no frame pose")
        ts = sample.get("id", {}).get("timestamp")
        if ts is not None:
            t_us = self._timestamp(ts, where)
        elif lidar is not None:
            t_us = self._datum_time(lidar, "point_cloud", where)
        else:
            t_us = cameras[0].timestamp_us if cameras else 0
        return Frame(
            scene=scene_id,
            index=index,
            timestamp_us=t_us,
            cameras=cameras,
            load_points=self._points_loader(lidar, scene_dir, where) if error is None else _no_points,
            T_world_ego=T_world_ego,
            warnings=warnings,
            meta={"sample_index": pos},
            error=error,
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
        """One image datum; a missing/invalid calibration entry, pose or path becomes ``Camera.error``
        (this camera's row is an error row naming the file and record; the others are labelled)."""
        name = str(d["id"]["name"])
        img = d["datum"]["image"]
        rel = self._rel(scene_dir, str(img.get("filename", "")))
        try:
            width, height = int(img["width"]), int(img["height"])
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{where}: image datum {name} needs integer 'width' and 'height'") from e
        K, dist, T_ego_cam, T_world_ego = np.eye(3), None, np.eye(4), np.eye(4)
        read: Callable[[], bytes] = _no_bytes
        error = None
        try:
            if name.lower() not in calib:
                raise DatasetError(f"{where}: camera {name} has no entry in calibration names {sorted(calib)}")
            intr, T_vehicle_cam, calib_path = calib[name.lower()]
            if isinstance(T_vehicle_cam, str):
                raise DatasetError(T_vehicle_cam)
            K, dist = self._intrinsics(intr, f"{calib_path}: intrinsics of {name} (used by {where})")
            pose_WC = dgp_pose(img.get("pose"), f"{where}: {name} datum pose")
            read = _file_reader(resolve_inside(self.root, rel, "image"), "image")
            T_ego_cam, T_world_ego = T_vehicle_cam.copy(), pose_WC @ inv_T(T_vehicle_cam)
        except DatasetError as exc:
            error = f"{exc}"
        return Camera(
            name=name,
            image_path=rel,
            width=width,
            height=height,
            K=K,
            T_ego_cam=T_ego_cam,
            T_world_ego=T_world_ego,
            timestamp_us=self._datum_time(d, "image", where),
            read_bytes=read,
            distortion=dist,
            meta={"datum_key": d.get("key")},
            error=error,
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
