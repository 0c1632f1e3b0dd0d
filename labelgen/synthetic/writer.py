"""Writer of the nuScenes v1.0 layout (``docs/formats.md``, nuScenes) for the synthetic world.

Public: :class:`NuScenesWriter`, :func:`token`, :func:`write_npz`.

Writes ``<root>/<version>/*.json`` (all 13 tables the devkit loads; unused ones as empty lists; a
``map`` record with a PNG mask and ``log_tokens`` covering every log), sensor blobs under
``samples/<CHANNEL>/`` (keyframes) and ``sweeps/<CHANNEL>/`` (intermediate LiDAR sweeps), named
``<log prefix>__<CHANNEL>__<timestamp>.<ext>``. Tokens are md5 hex strings of stable keys, so a
world is byte-identical for a given seed. Everything is deterministic (no wall-clock times, not
even inside zip headers).
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np

from labelgen.geometry import rot_to_quat

__all__ = ["NuScenesWriter", "token", "write_npz"]

TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)


def token(*key: object) -> str:
    """A nuScenes-style 32-hex token from a stable key."""
    return hashlib.md5("/".join(str(k) for k in key).encode()).hexdigest()


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Like ``np.savez_compressed`` but byte-deterministic (fixed zip timestamps)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            data = io.BytesIO()
            np.lib.format.write_array(data, np.asarray(arr), allow_pickle=False)
            zf.writestr(info, data.getvalue())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.getvalue())


def _pose_fields(T: np.ndarray) -> tuple[list[float], list[float]]:
    return [float(v) for v in T[:3, 3]], [float(v) for v in rot_to_quat(T[:3, :3])]


class NuScenesWriter:
    """Accumulates table records and writes blobs under ``root``; :meth:`finish` writes the tables."""

    def __init__(self, root: Path, seed: int, version: str = "v1.0-mini") -> None:
        self.root = Path(root)
        self.seed = seed
        self.version = version
        self.tables: dict[str, list[dict]] = {t: [] for t in TABLES}
        self.sensor_tokens: dict[str, str] = {}

    def sensor(self, channel: str, modality: str) -> str:
        if channel not in self.sensor_tokens:
            tok = token(self.seed, "sensor", channel)
            self.sensor_tokens[channel] = tok
            self.tables["sensor"].append({"token": tok, "channel": channel, "modality": modality})
        return self.sensor_tokens[channel]

    def calibrated_sensor(self, key: str, sensor_token: str, T_ego_sensor: np.ndarray, K: np.ndarray | None) -> str:
        tok = token(self.seed, "calibrated_sensor", key)
        t, q = _pose_fields(T_ego_sensor)
        self.tables["calibrated_sensor"].append(
            {
                "token": tok,
                "sensor_token": sensor_token,
                "translation": t,
                "rotation": q,
                "camera_intrinsic": [] if K is None else [[float(v) for v in row] for row in K],
            }
        )
        return tok

    def ego_pose(self, key: str, T_world_ego: np.ndarray, timestamp_us: int) -> str:
        tok = token(self.seed, "ego_pose", key)
        t, q = _pose_fields(T_world_ego)
        t[2] = 0.0  # nuScenes localisation is planar: ego_pose z is always 0
        self.tables["ego_pose"].append({"token": tok, "timestamp": int(timestamp_us), "rotation": q, "translation": t})
        return tok

    def log(self, key: str, logfile: str, date: str) -> str:
        tok = token(self.seed, "log", key)
        self.tables["log"].append(
            {
                "token": tok,
                "logfile": logfile,
                "vehicle": "synth",
                "date_captured": date,
                "location": "labelgen-synthetic",
            }
        )
        return tok

    def scene(self, name: str, log_token: str, sample_tokens: list[str], description: str) -> str:
        tok = token(self.seed, "scene", name)
        self.tables["scene"].append(
            {
                "token": tok,
                "log_token": log_token,
                "nbr_samples": len(sample_tokens),
                "first_sample_token": sample_tokens[0],
                "last_sample_token": sample_tokens[-1],
                "name": name,
                "description": description,
            }
        )
        return tok

    def samples(self, scene_token: str, sample_tokens: list[str], timestamps: list[int]) -> None:
        for i, (tok, ts) in enumerate(zip(sample_tokens, timestamps, strict=True)):
            self.tables["sample"].append(
                {
                    "token": tok,
                    "timestamp": int(ts),
                    "prev": sample_tokens[i - 1] if i > 0 else "",
                    "next": sample_tokens[i + 1] if i + 1 < len(sample_tokens) else "",
                    "scene_token": scene_token,
                }
            )

    def sample_data_chain(self, records: list[dict]) -> None:
        """Add the sample_data of one sensor of one scene, in time order, linked by prev/next."""
        for i, r in enumerate(records):
            r["prev"] = records[i - 1]["token"] if i > 0 else ""
            r["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""
            self.tables["sample_data"].append(r)

    def blob(self, rel_path: str, data: bytes) -> None:
        path = self.root / rel_path
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)

    def map_mask(self, log_tokens: list[str]) -> None:
        """One ``semantic_prior`` map record with a small PNG mask (the road band) for all logs."""
        mask = np.zeros((64, 256), np.uint8)
        mask[24:40, :] = 255
        ok, png = cv2.imencode(".png", mask)
        if not ok:
            raise RuntimeError("OpenCV could not encode the map mask PNG")
        tok = token(self.seed, "map")
        rel = f"maps/{tok}.png"
        self.blob(rel, png.tobytes())
        self.tables["map"].append(
            {"token": tok, "log_tokens": list(log_tokens), "category": "semantic_prior", "filename": rel}
        )

    def finish(self) -> None:
        folder = self.root / self.version
        folder.mkdir(parents=True, exist_ok=True)
        for name in TABLES:
            (folder / f"{name}.json").write_text(json.dumps(self.tables[name], indent=1) + "\n")
