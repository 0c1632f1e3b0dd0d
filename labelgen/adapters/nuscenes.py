"""nuScenes v1.0 adapter (reads the JSON tables itself; the devkit is never imported here).

Public: :class:`NuScenesAdapter` (registered as ``"nuscenes"``), with
:meth:`NuScenesAdapter.scenes`, :meth:`NuScenesAdapter.frames` and
:meth:`NuScenesAdapter.lidar_points` (world points plus per-point time lag of one LiDAR
sample_data and its previous sweeps).

What it produces:

* One :class:`~labelgen.types.Scene` per ``scene`` record: ``id`` = scene name, ``split`` = the
  table folder (``v1.0-mini``, ``v1.0-trainval``...), ``num_frames`` = ``nbr_samples``.
* One :class:`~labelgen.types.Frame` per keyframe ``sample`` (2 Hz), reached from
  ``first_sample_token`` through ``next``. Cameras: every keyframe camera sample_data of the
  sample, in the devkit order CAM_FRONT_LEFT, CAM_FRONT, CAM_FRONT_RIGHT, CAM_BACK_LEFT,
  CAM_BACK, CAM_BACK_RIGHT, then any other camera channel sorted by name.
* ``T_ego_cam`` from the camera's ``calibrated_sensor``; ``T_world_ego`` from the ego_pose of the
  camera's own sample_data (the camera timestamp, as the devkit's ``map_pointcloud_to_image``);
  ``K`` = ``camera_intrinsic``; no distortion (nuScenes images are undistorted).
  ``Frame.T_world_ego`` = the ego_pose of the keyframe ``LIDAR_TOP`` sample_data (the sample
  timestamp), the frame's reference pose.
* LiDAR: ``LIDAR_TOP`` ``.pcd.bin`` (5 float32 per point: x, y, z, intensity, ring). The
  keyframe sweep is transformed sensor -> ego(t_sweep) -> world with its own calibrated_sensor and
  ego_pose. With ``sweeps=K`` the K previous sweeps (``sample_data.prev``) are added, each with
  its own calibration and ego pose, which is the devkit's ego-motion compensation through the
  world frame (``PointCloud.from_file_multisweep``).

``remove_close_m``: the devkit's square ``remove_close`` (drop ``|x| < r and |y| < r`` in the
sweep's own sensor frame) is applied to the aggregated *previous* sweeps only. The keyframe sweep
is left untouched, so that it equals the input of the devkit's ``map_pointcloud_to_image``
(which does not remove close points; the 1 m ``min_depth`` of the projection drops the ego
vehicle's own returns in front of each camera anyway). Note the devkit's multisweep loader also
applies it to the keyframe; this adapter deliberately does not.

Options (:class:`NuScenesAdapter.Options`): ``sweeps``, ``remove_close_m``. Data identity: the
content of every ``*.json`` table of the version folder.

Tables are parsed once per adapter instance and indexed by token; listing scenes reads only
``scene.json`` and ``sensor.json``. Sensor blobs are read lazily (``Frame.load_points``, ``Camera.read_bytes``), so
a missing or truncated file is a per-frame / per-image :class:`DatasetError`, not a failure to
enumerate the scene.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from labelgen.adapters import Adapter, DatasetError, IdentityDigest, option, register, resolve_inside
from labelgen.geometry import make_T, quat_to_rot, transform_points
from labelgen.types import Camera, Frame, Scene

__all__ = ["NuScenesAdapter", "DEVKIT_CAMERA_ORDER", "LIDAR_CHANNEL"]

# The devkit's camera order (NuScenes.render_sample's valid channels).
DEVKIT_CAMERA_ORDER = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)
LIDAR_CHANNEL = "LIDAR_TOP"
_FLOATS_PER_POINT = 5
_BYTES_PER_POINT = 4 * _FLOATS_PER_POINT

# Tables this adapter reads, with the fields it uses (checked when indexing).
_TABLE_FIELDS: dict[str, tuple[str, ...]] = {
    "scene": ("token", "name", "nbr_samples", "first_sample_token"),
    "sample": ("token", "timestamp", "next"),
    "sample_data": (
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "filename",
        "timestamp",
        "is_key_frame",
        "width",
        "height",
        "prev",
    ),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "sensor": ("token", "channel", "modality"),
    "ego_pose": ("token", "translation", "rotation"),
}


def _pose(record: dict, table: str) -> np.ndarray:
    """4x4 transform of a calibrated_sensor / ego_pose record (rotation (w,x,y,z), translation)."""
    try:
        R = quat_to_rot(np.asarray(record["rotation"], dtype=np.float64).reshape(4))
        t = np.asarray(record["translation"], dtype=np.float64).reshape(3)
    except (ValueError, TypeError) as e:
        raise DatasetError(
            f"{table}.json record {record.get('token')!r}: rotation must be 4 numbers (w, x, y, z) and "
            f"translation 3 numbers ({e})"
        ) from e
    return make_T(R, t)


@register
class NuScenesAdapter(Adapter):
    """nuScenes v1.0 (any ``v1.0-*`` table folder): 2 Hz keyframes, six cameras, LIDAR_TOP.

    Args:
        root: the nuScenes root (contains ``samples/``, ``sweeps/`` and ``v1.0-*/``).
        version: table folder name, default ``v1.0-mini``.
        split: unused (nuScenes splits are scene lists, selected by the caller).
        options: :class:`NuScenesAdapter.Options`.
    """

    name: ClassVar[str] = "nuscenes"
    description: ClassVar[str] = "nuScenes v1.0 (JSON tables): 2 Hz keyframes, 6 cameras 1600x900, LIDAR_TOP 20 Hz"
    needs: ClassVar[str] = "root with v1.0-<version>/*.json tables and the samples/ (and sweeps/ for sweeps>0) folders"

    @dataclass(frozen=True)
    class Options:
        sweeps: int = option(0, "previous LiDAR sweeps aggregated with each keyframe (0 = keyframe only)", min=0)
        remove_close_m: float = option(
            1.0,
            "square half-size (m) of the devkit's remove_close applied to previous sweeps in their sensor frame "
            "(0 disables; the keyframe sweep never gets it)",
            min=0.0,
        )

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Options | None = None
    ) -> None:
        version = version or "v1.0-mini"
        super().__init__(root, version, split, options)
        if not version.startswith("v1.0-") or "/" in version or "\\" in version:
            raise DatasetError(f"nuScenes version {version!r} is not a v1.0-* table folder name (e.g. v1.0-mini)")
        self.version: str = version
        self.sweeps: int = self.options.sweeps
        self.remove_close_m: float = self.options.remove_close_m
        self.table_dir = self.root / version
        # Fail early, before any parsing, if a table is missing: the usual mistake is a wrong --root.
        for table in _TABLE_FIELDS:
            self._table_path(table)
        self._tables: dict[str, dict[str, dict]] = {}
        self._scene_by_name: dict[str, dict] | None = None
        self._channel_of_cs: dict[str, tuple[str, str]] | None = None
        self._sample_index: dict[str, dict[str, str]] | None = None

    def _identity_files(self, digest: IdentityDigest) -> None:
        """Every JSON table of the version folder, by content."""
        for path in sorted(self.table_dir.glob("*.json")):
            digest.add_content(path)

    # ----------------------------------------------------------------------------------------
    # Tables

    def _table_path(self, table: str) -> Path:
        path = self.table_dir / f"{table}.json"
        if not path.is_file():
            raise DatasetError(
                f"{path} not found: is --root the nuScenes root containing {self.version}/? "
                f"(pass --version for another table folder, e.g. v1.0-trainval)"
            )
        return path

    def _table(self, table: str) -> dict[str, dict]:
        """Records of ``table`` by token (parsed once per instance)."""
        if table in self._tables:
            return self._tables[table]
        path = self._table_path(table)
        try:
            with open(path, encoding="utf-8") as f:
                records = json.load(f)
        except json.JSONDecodeError as e:
            raise DatasetError(
                f"{path}: malformed JSON ({e.msg} at line {e.lineno}, column {e.colno}); re-extract the "
                f"nuScenes metadata archive"
            ) from e
        except (OSError, UnicodeDecodeError) as e:
            raise DatasetError(f"{path}: cannot read table ({e})") from e
        if not isinstance(records, list):
            raise DatasetError(f"{path}: expected a JSON array of records, got {type(records).__name__}")
        fields = _TABLE_FIELDS[table]
        index: dict[str, dict] = {}
        for i, rec in enumerate(records):
            if not isinstance(rec, dict) or any(k not in rec for k in fields):
                missing = [k for k in fields if not isinstance(rec, dict) or k not in rec]
                raise DatasetError(f"{path}: record {i} lacks field(s) {missing}; expected {list(fields)}")
            index[rec["token"]] = rec
        self._tables[table] = index
        return index

    def _get(self, table: str, token: str, referrer: str) -> dict:
        try:
            return self._table(table)[token]
        except KeyError:
            raise DatasetError(
                f"{self.table_dir / (table + '.json')}: no record with token {token!r} (referenced by {referrer})"
            ) from None

    def _sensor_of_cs(self) -> dict[str, tuple[str, str]]:
        """calibrated_sensor token -> (channel, modality)."""
        if self._channel_of_cs is None:
            out = {}
            for tok, cs in self._table("calibrated_sensor").items():
                s = self._get("sensor", cs["sensor_token"], f"calibrated_sensor {tok}")
                out[tok] = (s["channel"], s["modality"])
            self._channel_of_cs = out
        return self._channel_of_cs

    def _sample_data_index(self) -> dict[str, dict[str, str]]:
        """sample token -> {channel: keyframe sample_data token} (the devkit's ``sample['data']``)."""
        if self._sample_index is None:
            cs_channel = self._sensor_of_cs()
            index: dict[str, dict[str, str]] = {}
            for tok, sd in self._table("sample_data").items():
                if not sd["is_key_frame"]:
                    continue
                cs_tok = sd["calibrated_sensor_token"]
                if cs_tok not in cs_channel:
                    raise DatasetError(
                        f"{self.table_dir / 'calibrated_sensor.json'}: no record {cs_tok!r} (referenced by "
                        f"sample_data {tok})"
                    )
                index.setdefault(sd["sample_token"], {})[cs_channel[cs_tok][0]] = tok
            self._sample_index = index
        return self._sample_index

    def _scenes_by_name(self) -> dict[str, dict]:
        if self._scene_by_name is None:
            self._scene_by_name = {rec["name"]: rec for rec in self._table("scene").values()}
        return self._scene_by_name

    # ----------------------------------------------------------------------------------------
    # Public API

    def scenes(self) -> list[Scene]:
        """All scenes of the table folder, in ``scene.json`` order (reads only scene and sensor tables)."""
        cams = self._camera_count_hint()
        out = []
        for rec in self._scenes_by_name().values():
            n = int(rec["nbr_samples"])
            out.append(Scene(id=rec["name"], dataset=self.name, split=self.version, num_frames=n, num_images=n * cams))
        return out

    def _camera_count_hint(self) -> int:
        """Number of camera channels among the sensors (six for nuScenes)."""
        return sum(1 for s in self._table("sensor").values() if s["modality"] == "camera")

    def camera_channels(self) -> list[str]:
        """Camera channels present among the sensors: devkit order first, then extras sorted."""
        present = {s["channel"] for s in self._table("sensor").values() if s["modality"] == "camera"}
        return [c for c in DEVKIT_CAMERA_ORDER if c in present] + sorted(present - set(DEVKIT_CAMERA_ORDER))

    def frames(self, scene_id: str) -> Iterator[Frame]:
        """Keyframes of ``scene_id`` (2 Hz) in time order, following ``first_sample_token``/``next``."""
        scenes = self._scenes_by_name()
        if scene_id not in scenes:
            raise DatasetError(
                f"scene {scene_id!r} not in {self.table_dir / 'scene.json'} ({len(scenes)} scenes, e.g. "
                f"{', '.join(list(scenes)[:3])})"
            )
        scene = scenes[scene_id]
        channels = self.camera_channels()
        data_index = self._sample_data_index()
        token = scene["first_sample_token"]
        seen: set[str] = set()
        index = 0
        while token:
            if token in seen:
                raise DatasetError(f"{self.table_dir / 'sample.json'}: scene {scene_id} has a cycle at sample {token}")
            seen.add(token)
            sample = self._get("sample", token, f"scene {scene_id}")
            data = data_index.get(token, {})
            cameras = [self._camera(ch, data[ch]) for ch in channels if ch in data]
            lidar_token = data.get(LIDAR_CHANNEL)
            warnings: list[str] = []
            T_world_ego = None
            if lidar_token is None:
                warnings.append(f"sample {token} has no keyframe {LIDAR_CHANNEL}: no frame ego pose, no LiDAR")
            else:
                T_world_ego = self._lidar_ego_pose(lidar_token)
                if T_world_ego is None:
                    warnings.append(f"{LIDAR_CHANNEL} sample_data {lidar_token}: ego_pose record missing or malformed")
            yield Frame(
                scene=scene_id,
                index=index,
                timestamp_us=int(sample["timestamp"]),
                cameras=cameras,
                load_points=self._points_loader(lidar_token, token),
                T_world_ego=T_world_ego,
                warnings=warnings,
                meta={"sample_token": token, "lidar_token": lidar_token, "sweeps": self.sweeps},
            )
            index += 1
            token = sample["next"]

    def _lidar_ego_pose(self, lidar_token: str) -> np.ndarray | None:
        """The keyframe's ego pose (at the LiDAR timestamp), the frame pose readers use as reference.

        ``None`` when its records are broken: that frame's LiDAR load then fails with the message
        naming the file, so the error is reported in the rows rather than failing the whole scene.
        """
        try:
            sd = self._get("sample_data", lidar_token, "keyframe ego pose")
            return _pose(self._get("ego_pose", sd["ego_pose_token"], f"sample_data {lidar_token}"), "ego_pose")
        except (DatasetError, KeyError):
            return None

    def lidar_points(self, lidar_token: str) -> tuple[np.ndarray, np.ndarray]:
        """World-frame points (N, 3) float64 and time lag (N,) int64 µs of a LiDAR sample_data.

        The sweep itself (lag 0, no close-point removal) comes first, then up to ``sweeps``
        previous sweeps, newest first, each ego-motion compensated with its own ego_pose and
        cleaned with the square ``remove_close_m`` in its own sensor frame. Raises
        :class:`DatasetError` naming the file for a missing or truncated blob.
        """
        sd = self._get("sample_data", lidar_token, "lidar_points")
        t_ref = int(sd["timestamp"])
        clouds, lags = [], []
        for k in range(self.sweeps + 1):
            pts = self._read_pcd_bin(sd)
            if k > 0 and self.remove_close_m > 0:
                r = self.remove_close_m
                pts = pts[~((np.abs(pts[:, 0]) < r) & (np.abs(pts[:, 1]) < r))]
            cs = self._get("calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}")
            ep = self._get("ego_pose", sd["ego_pose_token"], f"sample_data {sd['token']}")
            # One fused float64 transform per sweep: world <- ego(t_sweep) <- sensor.
            T = _pose(ep, "ego_pose") @ _pose(cs, "calibrated_sensor")
            clouds.append(transform_points(T, pts))
            lags.append(np.full(len(pts), t_ref - int(sd["timestamp"]), dtype=np.int64))
            if not sd["prev"]:
                break
            sd = self._get("sample_data", sd["prev"], f"sample_data {sd['token']}.prev")
        if len(clouds) == 1:  # the keyframe alone: skip a copy of the cloud
            return clouds[0], lags[0]
        return np.concatenate(clouds, axis=0), np.concatenate(lags)

    # ----------------------------------------------------------------------------------------
    # Builders

    def _blob_path(self, sd: dict) -> Path:
        return resolve_inside(self.root, sd["filename"], what=f"sample_data {sd['token']} filename")

    def _read_pcd_bin(self, sd: dict) -> np.ndarray:
        """(N, 3) float64 sensor-frame xyz of a ``.pcd.bin`` (5 float32 per point)."""
        path = self._blob_path(sd)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(
                f"{path}: LiDAR file not found (sample_data {sd['token']}); extract the nuScenes "
                f"{'samples' if sd['is_key_frame'] else 'sweeps'}/ archive into {self.root}"
            ) from None
        except OSError as e:
            raise DatasetError(f"{path}: cannot read LiDAR file ({e})") from e
        if len(raw) % _BYTES_PER_POINT:
            raise DatasetError(
                f"{path}: {len(raw)} bytes is not a multiple of {_BYTES_PER_POINT}; a nuScenes .pcd.bin holds "
                f"{_FLOATS_PER_POINT} float32 per point (x, y, z, intensity, ring): the file is truncated or "
                f"not a nuScenes LiDAR sweep, re-download it"
            )
        pts = np.frombuffer(raw, dtype="<f4").reshape(-1, _FLOATS_PER_POINT)
        return pts[:, :3].astype(np.float64)

    def _points_loader(self, lidar_token: str | None, sample_token: str) -> Callable[[], np.ndarray]:
        def load() -> np.ndarray:
            if lidar_token is None:
                raise DatasetError(
                    f"{self.table_dir / 'sample_data.json'}: sample {sample_token} has no keyframe {LIDAR_CHANNEL} "
                    f"sample_data"
                )
            return self.lidar_points(lidar_token)[0]

        return load

    def _camera(self, channel: str, sd_token: str) -> Camera:
        sd = self._get("sample_data", sd_token, f"camera {channel}")
        where = f"sample_data {sd_token}"
        cs = self._get("calibrated_sensor", sd["calibrated_sensor_token"], where)
        ep = self._get("ego_pose", sd["ego_pose_token"], where)
        try:
            K = np.asarray(cs["camera_intrinsic"], dtype=np.float64).reshape(3, 3)
        except (ValueError, TypeError) as e:
            raise DatasetError(
                f"{self.table_dir / 'calibrated_sensor.json'}: record {cs['token']} ({channel}) camera_intrinsic "
                f"is not a 3x3 matrix: {cs['camera_intrinsic']!r}"
            ) from e
        return Camera(
            name=channel,
            image_path=sd["filename"],
            width=int(sd["width"]),
            height=int(sd["height"]),
            K=K,
            T_ego_cam=_pose(cs, "calibrated_sensor"),
            T_world_ego=_pose(ep, "ego_pose"),
            timestamp_us=int(sd["timestamp"]),
            read_bytes=self._bytes_reader(sd),
            distortion=None,
            meta={"sample_data_token": sd_token},
        )

    def _bytes_reader(self, sd: dict) -> Callable[[], bytes]:
        def read() -> bytes:
            path = self._blob_path(sd)
            try:
                return path.read_bytes()
            except FileNotFoundError:
                raise DatasetError(
                    f"{path}: image not found (sample_data {sd['token']}); extract the nuScenes samples/ archive "
                    f"into {self.root}"
                ) from None
            except OSError as e:
                raise DatasetError(f"{path}: cannot read image ({e})") from e

        return read
