"""nuScenes v1.0 adapter (reads the JSON tables itself; the devkit is never imported here).

Public: :class:`NuScenesAdapter` (registered as ``"nuscenes"``), with
:meth:`NuScenesAdapter.scenes`, :meth:`NuScenesAdapter.frames` and
:meth:`NuScenesAdapter.lidar_points` (world points plus per-point time lag of one LiDAR
sample_data and its previous sweeps).

What it produces:

* One :class:`~labelgen.types.Scene` per ``scene`` record: ``id`` = scene name, ``split`` = the
  selected split (``train``, ``val``...; with the default ``all``, the table folder ``v1.0-mini``,
  ``v1.0-trainval``...), ``num_frames`` = ``nbr_samples``.
* Splits (the ``split`` argument, ``labelgen build --split``): ``all`` (default: every scene of the
  table folder) or one of the official scene lists ``train`` (700 scenes), ``val`` (150), ``test``
  (150), ``mini_train`` (8), ``mini_val`` (2), copied from the nuScenes devkit's
  ``nuscenes/utils/splits.py`` into ``nuscenes_splits.json`` (package data; its ``source`` names
  the devkit version). Scenes of the table folder outside the list are left out
  (:meth:`NuScenesAdapter.notes` says how many); a root holding none of the list's scenes (the
  synthetic world, a custom sample) is a :class:`DatasetError` saying so; an unknown split name is
  one listing the known ones.
* One :class:`~labelgen.types.Frame` per keyframe ``sample`` (~2 Hz), reached from
  ``first_sample_token`` through ``next``, subsampled by time with ``rate_hz``
  (:mod:`labelgen.adapters.sampling`; the default 2.0 keeps every keyframe, 1.0 every other one);
  ``Frame.index`` counts the kept keyframes. Two scene records with the same name are an error
  naming ``scene.json`` (the name is the scene id). Cameras: every keyframe camera sample_data of the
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

Geometry is validated where it is read (:mod:`labelgen.adapters.validate`): a camera whose
``calibrated_sensor`` (unit quaternion, finite translation, ``camera_intrinsic`` with positive
focal lengths) or ``ego_pose`` record is missing or invalid gets ``Camera.error`` naming the table
file and record (its row is an error row; the other cameras are labelled); an invalid or missing
keyframe LiDAR ego pose gives ``Frame.error`` (identity placeholder pose; every row of the frame
carries the error). A 0-byte ``.pcd.bin`` is an error naming the file; non-finite points are dropped.

Options (:class:`NuScenesAdapter.Options`): ``rate_hz``, ``sweeps``, ``remove_close_m``. Data
identity: the content of every ``*.json`` table of the version folder.

Tables are parsed once per adapter instance and indexed by token; listing scenes reads only
``scene.json`` and ``sensor.json`` (plus ``sample.json`` for the kept-frame counts when ``rate_hz``
is finite). Sensor blobs are read lazily (``Frame.load_points``, ``Camera.read_bytes``), so
a missing or truncated file is a per-frame / per-image :class:`DatasetError`, not a failure to
enumerate the scene.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from labelgen.adapters import Adapter, DatasetError, IdentityDigest, Licence, option, register, resolve_inside
from labelgen.adapters import validate as check
from labelgen.adapters.sampling import keeps_all, rate_option, select_by_rate
from labelgen.geometry import make_T, transform_points
from labelgen.types import Camera, Frame, Scene

__all__ = ["NuScenesAdapter", "DEVKIT_CAMERA_ORDER", "LIDAR_CHANNEL", "SPLITS", "official_splits"]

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


# The split names the adapter accepts: every scene, or one of the official scene lists.
SPLITS: tuple[str, ...] = ("all", "train", "val", "test", "mini_train", "mini_val")
_SPLITS_FILE = "nuscenes_splits.json"
_OFFICIAL: dict[str, Any] | None = None


def official_splits() -> dict[str, Any]:
    """The official scene lists (package data ``nuscenes_splits.json``, written from the nuScenes
    devkit by ``scripts/nuscenes_splits.py``): ``{"source": {...}, "versions": {split: table
    folder}, "splits": {split: [scene names]}}``. Read once per process."""
    global _OFFICIAL
    if _OFFICIAL is None:
        from importlib import resources

        text = resources.files("labelgen.adapters").joinpath(_SPLITS_FILE).read_text(encoding="utf-8")
        _OFFICIAL = json.loads(text)
    return _OFFICIAL


def _pose(record: dict, path: Path) -> np.ndarray:
    """4x4 transform of a calibrated_sensor / ego_pose record (rotation (w,x,y,z), translation) of
    the table file ``path``; a :class:`~labelgen.adapters.validate.GeometryError` naming the file and
    the record when the quaternion is not a unit quaternion or a number is not finite."""
    where = f"{path}: record {record.get('token')!r}"
    R = check.quat_rotation(record["rotation"], where, "rotation (w, x, y, z)")
    t = check.translation(record["translation"], where)
    return make_T(R, t)


@register
class NuScenesAdapter(Adapter):
    """nuScenes v1.0 (any ``v1.0-*`` table folder): 2 Hz keyframes, six cameras, LIDAR_TOP.

    Args:
        root: the nuScenes root (contains ``samples/``, ``sweeps/`` and ``v1.0-*/``).
        version: table folder name, default ``v1.0-mini``.
        split: ``all`` (default, every scene) or an official scene list: ``train``, ``val``,
            ``test``, ``mini_train``, ``mini_val``.
        options: :class:`NuScenesAdapter.Options`.
    """

    name: ClassVar[str] = "nuscenes"
    description: ClassVar[str] = "nuScenes v1.0 (JSON tables): 2 Hz keyframes, 6 cameras 1600x900, LIDAR_TOP 20 Hz"
    needs: ClassVar[str] = (
        "root with v1.0-<version>/*.json tables and the samples/ (and sweeps/ for sweeps>0) folders; "
        "--split all (default) or an official scene list: train, val, test, mini_train, mini_val"
    )
    licence: ClassVar[Licence] = Licence(
        name="CC BY-NC-SA 4.0",
        hf_id="cc-by-nc-sa-4.0",
        url="https://www.nuscenes.org/terms-of-use",
        data="nuScenes (Motional)",
    )

    @dataclass(frozen=True)
    class Options:
        sweeps: int = option(0, "previous LiDAR sweeps aggregated with each keyframe (0 = keyframe only)", min=0)
        remove_close_m: float = option(
            1.0,
            "square half-size (m) of the devkit's remove_close applied to previous sweeps in their sensor frame "
            "(0 disables; the keyframe sweep never gets it)",
            min=0.0,
        )
        rate_hz: float = rate_option("applied to the ~2 Hz keyframes (samples), which 2.0 all keeps")

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Options | None = None
    ) -> None:
        version = version or "v1.0-mini"
        super().__init__(root, version, split, options)
        if not version.startswith("v1.0-") or "/" in version or "\\" in version:
            raise DatasetError(f"nuScenes version {version!r} is not a v1.0-* table folder name (e.g. v1.0-mini)")
        self.version: str = version
        self.sweeps: int = self.options.sweeps
        self.rate_hz: float = self.options.rate_hz
        self.remove_close_m: float = self.options.remove_close_m
        self.table_dir = self.root / version
        # Fail early, before any parsing, if a table is missing: the usual mistake is a wrong --root.
        for table in _TABLE_FIELDS:
            self._table_path(table)
        self._tables: dict[str, dict[str, dict]] = {}
        self._scene_by_name: dict[str, dict] | None = None
        self._channel_of_cs: dict[str, tuple[str, str]] | None = None
        self._sample_index: dict[str, dict[str, str]] | None = None
        self.split_name: str = self._check_split(split)
        self._in_split: frozenset[str] | None = (
            None if self.split_name == "all" else frozenset(official_splits()["splits"][self.split_name])
        )
        self._left_out: int = 0  # scenes of the table folder outside the split (set by scenes())

    @staticmethod
    def _check_split(split: str | None) -> str:
        """The split's canonical name (``all`` for none); a :class:`DatasetError` listing the known
        splits for any other name."""
        if split is None or not str(split).strip():
            return "all"
        name = str(split).strip().lower()
        if name not in SPLITS:
            raise DatasetError(
                f"nuScenes split {split!r} is not an official split; known splits: {', '.join(SPLITS)} "
                "(all = every scene of the table folder; the others are the devkit's scene lists)"
            )
        return name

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
                f"(pass --dataset-version for another table folder, e.g. "
                f"{'v1.0-mini' if self.version != 'v1.0-mini' else 'v1.0-trainval'})"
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
            by_name: dict[str, dict] = {}
            for rec in self._table("scene").values():
                if rec["name"] in by_name:
                    raise DatasetError(
                        f"{self._table_path('scene')}: two scene records are named {rec['name']!r} (tokens "
                        f"{by_name[rec['name']]['token']} and {rec['token']}); scene names are the scene ids and "
                        "must be unique: fix the table"
                    )
                by_name[rec["name"]] = rec
            self._scene_by_name = by_name
        return self._scene_by_name

    def _sample_chain(self, scene_id: str, scene: dict) -> list[dict]:
        """The scene's samples (keyframes) in ``next`` order, from ``first_sample_token``."""
        token = scene["first_sample_token"]
        seen: set[str] = set()
        chain = []
        while token:
            if token in seen:
                raise DatasetError(f"{self.table_dir / 'sample.json'}: scene {scene_id} has a cycle at sample {token}")
            seen.add(token)
            sample = self._get("sample", token, f"scene {scene_id}")
            chain.append(sample)
            token = sample["next"]
        return chain

    def _kept(self, chain: list[dict]) -> list[dict]:
        """The samples kept at ``rate_hz`` (all of them for ~2 Hz keyframes at the default)."""
        return [chain[i] for i in select_by_rate([int(s["timestamp"]) for s in chain], self.rate_hz)]

    # ----------------------------------------------------------------------------------------
    # Public API

    def _selected(self) -> list[dict]:
        """The scene records of the split, in ``scene.json`` order (all of them for ``all``); a
        :class:`DatasetError` when the split lists none of the table folder's scenes."""
        records = list(self._scenes_by_name().values())
        if self._in_split is None:
            return records
        kept = [rec for rec in records if rec["name"] in self._in_split]
        self._left_out = len(records) - len(kept)
        if not kept:
            examples = ", ".join(rec["name"] for rec in records[:3]) or "none"
            folder = official_splits()["versions"][self.split_name]
            raise DatasetError(
                f"nuScenes split {self.split_name!r} (the official list of {len(self._in_split)} scenes, in "
                f"{folder}) lists no scene of {self._table_path('scene')} ({len(records)} scene(s), e.g. {examples}): "
                "this root is not that part of nuScenes (a synthetic world or a custom sample has its own scene "
                "names); build it with split all (the default)"
                + (
                    ""
                    if folder == self.version
                    else f", or read the table folder {folder} (--dataset-version {folder}) of a nuScenes root"
                )
            )
        return kept

    def notes(self) -> list[str]:
        """``skipped N scenes not in split S`` when the split left scenes of the table folder out."""
        if self._in_split is None:
            return []
        self._selected()
        if not self._left_out:
            return []
        return [
            f"skipped {self._left_out} scene(s) of {self.version} not in split {self.split_name} "
            "(the official nuScenes scene list)"
        ]

    def scenes(self) -> list[Scene]:
        """The scenes of the split (all by default), in ``scene.json`` order (reads only scene and
        sensor tables)."""
        cams = self._camera_count_hint()
        out = []
        split = self.version if self._in_split is None else self.split_name
        for rec in self._selected():
            n: int | None = int(rec["nbr_samples"])
            skipped: int | None = 0
            if not keeps_all(self.rate_hz):  # subsampling by time needs the keyframe timestamps
                try:
                    chain = self._sample_chain(rec["name"], rec)
                    n = len(self._kept(chain))
                    skipped = len(chain) - n
                except DatasetError:  # frames() reports the broken chain for this scene
                    n = skipped = None
            out.append(
                Scene(
                    id=rec["name"],
                    dataset=self.name,
                    split=split,
                    num_frames=n,
                    num_images=None if n is None else n * cams,
                    skipped_frames=skipped,
                )
            )
        return out

    def _camera_count_hint(self) -> int:
        """Number of camera channels among the sensors (six for nuScenes)."""
        return sum(1 for s in self._table("sensor").values() if s["modality"] == "camera")

    def camera_channels(self) -> list[str]:
        """Camera channels present among the sensors: devkit order first, then extras sorted."""
        present = {s["channel"] for s in self._table("sensor").values() if s["modality"] == "camera"}
        return [c for c in DEVKIT_CAMERA_ORDER if c in present] + sorted(present - set(DEVKIT_CAMERA_ORDER))

    def frames(self, scene_id: str) -> Iterator[Frame]:
        """Keyframes of ``scene_id`` in time order (following ``first_sample_token``/``next``), subsampled
        to ``rate_hz`` (the default keeps every ~2 Hz keyframe); ``Frame.index`` counts kept frames."""
        scenes = self._scenes_by_name()
        if scene_id not in scenes:
            raise DatasetError(
                f"scene {scene_id!r} not in {self.table_dir / 'scene.json'} ({len(scenes)} scenes, e.g. "
                f"{', '.join(list(scenes)[:3])})"
            )
        if self._in_split is not None and scene_id not in self._in_split:
            raise DatasetError(
                f"scene {scene_id!r} is not in nuScenes split {self.split_name!r} (the official scene list); "
                "pick a scene of that split, or build with split all"
            )
        channels = self.camera_channels()
        data_index = self._sample_data_index()
        for table in ("calibrated_sensor", "ego_pose"):  # a malformed table fails the scene, not one camera
            self._table(table)
        for index, sample in enumerate(self._kept(self._sample_chain(scene_id, scenes[scene_id]))):
            token = sample["token"]
            data = data_index.get(token, {})
            cameras = [self._camera(ch, data[ch]) for ch in channels if ch in data]
            lidar_token = data.get(LIDAR_CHANNEL)
            T_world_ego, error = None, None
            if lidar_token is None:
                error = (
                    f"{self.table_dir / 'sample_data.json'}: sample {token} has no keyframe {LIDAR_CHANNEL} "
                    "sample_data: no frame ego pose, no LiDAR"
                )
            else:
                T_world_ego, error = self._lidar_ego_pose(lidar_token)
            yield Frame(
                scene=scene_id,
                index=index,
                timestamp_us=int(sample["timestamp"]),
                cameras=cameras,
                load_points=self._points_loader(lidar_token, token),
                T_world_ego=T_world_ego,
                meta={"sample_token": token, "lidar_token": lidar_token, "sweeps": self.sweeps},
                error=error,
            )

    def _lidar_ego_pose(self, lidar_token: str) -> tuple[np.ndarray | None, str | None]:
        """The keyframe's ego pose (at the LiDAR timestamp), the frame pose readers use as reference,
        or ``(None, error)`` when its records are missing or invalid: the frame then carries the
        error (identity placeholder pose, ``load_points`` raises it), so the error is reported in the
        frame's rows rather than failing the whole scene."""
        try:
            sd = self._get("sample_data", lidar_token, "keyframe ego pose")
            ep = self._get("ego_pose", sd["ego_pose_token"], f"{LIDAR_CHANNEL} sample_data {lidar_token}")
            return _pose(ep, self.table_dir / "ego_pose.json"), None
        except DatasetError as exc:
            return None, f"{exc} (the ego pose of keyframe {LIDAR_CHANNEL} sample_data {lidar_token})"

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
            T = _pose(ep, self.table_dir / "ego_pose.json") @ _pose(cs, self.table_dir / "calibrated_sensor.json")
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
        if not raw:
            raise DatasetError(
                f"{path}: LiDAR file is empty (0 bytes), sample_data {sd['token']}; re-extract the nuScenes "
                f"{'samples' if sd['is_key_frame'] else 'sweeps'}/ archive"
            )
        if len(raw) % _BYTES_PER_POINT:
            raise DatasetError(
                f"{path}: {len(raw)} bytes is not a multiple of {_BYTES_PER_POINT}; a nuScenes .pcd.bin holds "
                f"{_FLOATS_PER_POINT} float32 per point (x, y, z, intensity, ring): the file is truncated or "
                f"not a nuScenes LiDAR sweep, re-download it"
            )
        pts = np.frombuffer(raw, dtype="<f4").reshape(-1, _FLOATS_PER_POINT)
        return check.finite_points(pts[:, :3].astype(np.float64))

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
        """The camera of one keyframe sample_data; a missing or invalid calibrated_sensor / ego_pose
        record becomes ``Camera.error`` (this camera's row is an error row, the others are labelled)."""
        sd = self._get("sample_data", sd_token, f"camera {channel}")
        where = f"sample_data {sd_token}"
        error = None
        K, T_ego_cam, T_world_ego = np.eye(3), np.eye(4), np.eye(4)
        try:
            cs = self._get("calibrated_sensor", sd["calibrated_sensor_token"], where)
            cs_path = self.table_dir / "calibrated_sensor.json"
            K = check.intrinsics(
                cs["camera_intrinsic"], f"{cs_path}: record {cs['token']!r} ({channel})", "camera_intrinsic"
            )
            T_ego_cam = _pose(cs, cs_path)
            ep = self._get("ego_pose", sd["ego_pose_token"], where)
            T_world_ego = _pose(ep, self.table_dir / "ego_pose.json")
        except DatasetError as exc:
            error = f"{exc} (camera {channel}, {where})"
        return Camera(
            name=channel,
            image_path=sd["filename"],
            width=int(sd["width"]),
            height=int(sd["height"]),
            K=K,
            T_ego_cam=T_ego_cam,
            T_world_ego=T_world_ego,
            timestamp_us=int(sd["timestamp"]),
            read_bytes=self._bytes_reader(sd),
            distortion=None,
            meta={"sample_data_token": sd_token},
            error=error,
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
