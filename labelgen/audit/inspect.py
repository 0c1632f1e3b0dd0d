"""``labelgen inspect``: one row's metadata and verdict, overlay images, and PLY export of a frame.

Public: :func:`open_scene`, :func:`find_shard`, :func:`read_rows`, :func:`first_frame`,
:func:`row_image`, :func:`render_overlays`, :func:`describe_row`, :func:`frame_points`,
:func:`write_ply`, :func:`read_ply`, :func:`view_points`, :func:`open3d_available`,
:class:`InspectError`, :class:`FramePoints`, ``OVERLAY_KINDS``, ``VERDICTS``.

Rows are read through :class:`labelgen.reader.LabelSet` opened on the one scene: label columns
from its shard joined with its current verdict table, so the verdict shown (and the
``accepted``/``rejected``/``error`` selection) is the build's current one, and blobs are read
only for the rows shown (one row group's column chunk at a time).

Overlays (all (H, W, 3) uint8 RGB at the image's resolution):

* ``image``: the camera image (grey when it cannot be read);
* ``lidar``: the sparse LiDAR depth as dots coloured by depth on the image;
* ``depth``: the aligned dense depth, same colour scale as ``lidar`` (black = no label);
* ``error``: ``|aligned - lidar| / lidar`` at the LiDAR pixels, as dots on the darkened image
  (0 = dark blue ... >= ``ERROR_CAP`` = yellow; magenta where LiDAR has no label under it).

PLY export: every labelled pixel of every camera of a frame, unprojected at its pixel centre with
``labelgen.geometry.unproject_depth`` (same distortion model as the projection), moved to the
reference frame of :meth:`labelgen.reader.LabelSet.reference_pose` (the ego frame of the scene's
first frame: its keyframe ego pose ``frame_T_world_ego``, or where a shard lacks it the pose of the
frame's first camera row), coloured by the image. Points are written camera by camera in shard row
order and, within a camera, in row-major pixel order, so a consumer can split them back per camera with
:attr:`FramePoints.counts`. The PLY is written with open3d when it is installed (``labelgen[viz]``)
and by a small numpy writer otherwise; both write binary little-endian ``double x y z`` and
``uchar red green blue``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labelgen.errors import LabelgenError
from labelgen.geometry import inv_T, unproject_depth
from labelgen.manifests.codec import CodecError, decode_depth
from labelgen.manifests.schema import BLOB_COLUMNS, COLUMNS, METRIC_COLUMNS
from labelgen.manifests.shards import shard_path
from labelgen.reader import LabelSet, ReaderError, row_label_size

__all__ = [
    "InspectError",
    "FramePoints",
    "OVERLAY_KINDS",
    "ERROR_CAP",
    "VERDICTS",
    "META_COLUMNS",
    "open_scene",
    "find_shard",
    "read_rows",
    "first_frame",
    "row_image",
    "render_overlays",
    "describe_row",
    "frame_points",
    "write_ply",
    "read_ply",
    "view_points",
    "open3d_available",
]

OVERLAY_KINDS = ("image", "lidar", "depth", "error")
# Row selections by verdict: accepted; rejected (no error); error (the sample could not be processed).
VERDICTS = ("accepted", "rejected", "error")
# Every column but the blobs: what describing a row needs.
META_COLUMNS = tuple(c for c in COLUMNS if c not in BLOB_COLUMNS)
ERROR_CAP = 0.5  # relative error at which the error overlay saturates
VIZ_HINT = (
    "install the optional viewer with `pip install 'labelgen[viz]'` (open3d; on Linux it also needs the system "
    "library libusb-1.0: `apt-get install libusb-1.0-0`)"
)


class InspectError(LabelgenError, ValueError):
    """The requested scene/frame/camera does not exist, or a file cannot be read; names it."""


# --- reading rows --------------------------------------------------------------------------------


def open_scene(out: Path | str | LabelSet, scene: str) -> LabelSet:
    """The build ``out`` opened on ``scene`` only (its shard and verdict table); an unknown scene
    or an unreadable build is an :class:`InspectError` naming the scenes there are."""
    if isinstance(out, LabelSet):
        if scene not in out.scenes():
            raise InspectError(f"scene {scene!r} is not in the build {out.out}; scenes: {_hint(out.scenes())}")
        return out
    out = Path(out)
    try:
        return LabelSet(out, scenes=[scene])
    except ReaderError as exc:
        if f"no scene {scene!r}" not in str(exc):
            raise InspectError(str(exc)) from None
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        manifest = {}
    known = sorted(
        s for entry in manifest.get("shards") or [] for s in (entry.get("scenes") or []) if isinstance(s, str)
    )
    raise InspectError(
        f"scene {scene!r} is not in the build {out} (no {shard_path(out, scene)}); scenes: {_hint(known)}"
    )


def _hint(names: list[str]) -> str:
    return (", ".join(names[:10]) + (" ..." if len(names) > 10 else "")) or "none"


def find_shard(out: Path | str, scene: str) -> Path:
    """The label shard of ``scene`` (as the manifest lists it)."""
    labels = open_scene(out, scene)
    return labels.shard_file(scene)


def _verdict_ok(row: Any, verdict: str | None) -> bool:
    if verdict is None:
        return True
    if verdict == "error":
        return row["error"] is not None
    if verdict == "rejected":
        return not row["accepted"] and row["error"] is None
    return bool(row["accepted"])


def _check_verdict(verdict: str | None) -> None:
    if verdict is not None and verdict not in VERDICTS:
        raise InspectError(f"verdict must be one of {', '.join(VERDICTS)}, not {verdict!r}")


def read_rows(
    out: Path | str | LabelSet,
    scene: str,
    frame: int | None = None,
    camera: str | None = None,
    columns: list[str] | None = None,
    verdict: str | None = None,
) -> list[dict[str, Any]]:
    """Rows of one scene (label columns joined with the current verdicts), optionally only one
    frame, camera and/or ``verdict`` (``accepted``, ``rejected`` or ``error``), in shard order.

    Only the requested ``columns`` are read (all when None): blobs of the selected rows only.
    """
    _check_verdict(verdict)
    labels = open_scene(out, scene)
    want = list(COLUMNS) if columns is None else list(columns)
    unknown = [c for c in want if c not in COLUMNS]
    if unknown:
        raise InspectError(f"unknown column(s) {', '.join(unknown)}; columns: {', '.join(COLUMNS)}")
    preds: dict[str, Any] = {}
    if frame is not None:
        preds["frame_index"] = int(frame)
    if camera is not None:
        preds["camera"] = camera
    if verdict is not None and verdict != "error":
        preds["accepted"] = verdict == "accepted"
    try:
        return [{c: row[c] for c in want} for row in labels.rows(scene, **preds) if _verdict_ok(row, verdict)]
    except ReaderError as exc:
        raise InspectError(str(exc)) from None


def _scene_rows(labels: LabelSet, scene: str) -> list[dict[str, Any]]:
    """frame_index, camera, accepted and error of every row of the scene (no blob is read)."""
    try:
        table = labels.scene_table(scene).select(["frame_index", "camera", "accepted", "error"])
    except ReaderError as exc:
        raise InspectError(str(exc)) from None
    return table.to_pylist()


def first_frame(out: Path | str | LabelSet, scene: str, verdict: str | None = None) -> int:
    """The scene's first frame (the lowest frame index), or the first one holding a ``verdict`` row."""
    _check_verdict(verdict)
    labels = open_scene(out, scene)
    rows = _scene_rows(labels, scene)
    frames = [r["frame_index"] for r in rows if _verdict_ok(r, verdict)]
    if not frames:
        what = f"{verdict} rows" if verdict else "rows"
        raise InspectError(f"{labels.out}: scene {scene!r} has no {what}")
    return int(min(frames))


def frames_of(out: Path | str | LabelSet, scene: str) -> str:
    """The scene's frame indices, for messages (the first 20)."""
    fi = sorted({r["frame_index"] for r in _scene_rows(open_scene(out, scene), scene)})
    return ", ".join(str(int(f)) for f in fi[:20]) + (" ..." if len(fi) > 20 else "")


def row_image(row: dict[str, Any], root: str | Path | None) -> tuple[np.ndarray | None, str | None]:
    """The row's RGB image and None, or None and the reason it cannot be read.

    The image comes from the ``image`` column when it was embedded, else from the dataset root
    recorded in the shard metadata plus ``image_path`` (which must stay inside the root).
    """
    from labelgen.adapters import DatasetError, resolve_inside

    data = row.get("image")
    where = "the embedded image column"
    if data is None:
        if root is None or not row.get("image_path"):
            return None, "no embedded image and no dataset root in the shard metadata"
        try:
            path = resolve_inside(Path(root), row["image_path"], "image")
        except DatasetError as exc:
            return None, str(exc)
        where = str(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            return None, f"{path}: cannot read the image ({exc.strerror or exc}); is the dataset root still there?"
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if arr is None:
        return None, f"{where}: not a decodable JPEG/PNG"
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB), None


def _decode(blob: bytes | None, what: str) -> np.ndarray | None:
    if blob is None:
        return None
    try:
        return decode_depth(blob)  # any codec, by its magic bytes
    except CodecError as exc:
        raise InspectError(f"{what}: {exc} (run `labelgen verify` on the build)") from None


# --- overlays ------------------------------------------------------------------------------------


def _depth_range(lidar: np.ndarray | None, dense: np.ndarray | None) -> tuple[float, float]:
    """Robust colour range shared by the LiDAR and dense overlays, so their colours compare."""
    for d in (lidar, dense):
        if d is not None and np.any(d > 0):
            lo, hi = np.percentile(d[d > 0], [2, 98])
            return float(max(lo, 0.1)), float(max(hi, lo + 1e-3))
    return 1.0, 80.0


def _colour(values: np.ndarray, lo: float, hi: float, cmap: int, reverse: bool = False) -> np.ndarray:
    """(N,) values -> (N, 3) uint8 RGB through an OpenCV colormap."""
    t = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    if reverse:
        t = 1.0 - t
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cmap)[:, 0, ::-1]  # BGR -> RGB
    return lut[np.rint(t * 255).astype(np.int64)]


def _paint_dots(canvas: np.ndarray, rows: np.ndarray, cols: np.ndarray, rgb: np.ndarray, radius: int) -> None:
    """Paint square dots of ``radius`` px around each pixel, vectorised over points (one pass per offset)."""
    h, w = canvas.shape[:2]
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            r, c = rows + dy, cols + dx
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            canvas[r[ok], c[ok]] = rgb[ok]


def render_overlays(
    row: dict[str, Any], image: np.ndarray | None, dot_radius: int | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The four overlays of a row (see the module docstring) and a legend dict (colour ranges).

    ``row`` needs ``width``, ``height``, ``depth`` and ``lidar_depth``; ``image`` may be None.
    """
    w, h = row_label_size(row)  # the stored size ([output] label_long_side)
    what = f"{row.get('scene')} frame {row.get('frame_index')} {row.get('camera')}"
    if image is not None and image.shape[:2] != (h, w) and image.shape[:2] == (row["height"], row["width"]):
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    lidar = _decode(row.get("lidar_depth"), f"lidar_depth of {what}")
    dense = _decode(row.get("depth"), f"depth of {what}")
    if image is None or image.shape[:2] != (h, w):
        image = np.full((h, w, 3), 96, np.uint8)
    radius = dot_radius if dot_radius is not None else max(1, round(w / 800))
    lo, hi = _depth_range(lidar, dense)
    legend: dict[str, Any] = {"depth_range_m": (lo, hi), "error_cap": ERROR_CAP, "lidar_pixels": 0}
    dim = (image.astype(np.float32) * 0.45).astype(np.uint8)

    lidar_img = image.copy()
    err_img = dim.copy()
    if lidar is not None:
        rr, cc = np.nonzero(lidar > 0)
        z = lidar[rr, cc]
        legend["lidar_pixels"] = int(rr.size)
        # Far first, so near points (drawn last) stay on top where dots overlap.
        order = np.argsort(-z, kind="stable")
        rr, cc, z = rr[order], cc[order], z[order]
        _paint_dots(lidar_img, rr, cc, _colour(z, lo, hi, cv2.COLORMAP_TURBO, reverse=True), radius)
        if dense is not None:
            a = dense[rr, cc]
            has = a > 0
            rel = np.where(has, np.abs(a - z) / z, 0.0)
            rgb = _colour(rel, 0.0, ERROR_CAP, cv2.COLORMAP_VIRIDIS)
            rgb[~has] = (255, 0, 255)
            # Worst errors drawn last so they are never hidden under good ones.
            o2 = np.argsort(np.where(has, rel, -1.0), kind="stable")
            _paint_dots(err_img, rr[o2], cc[o2], rgb[o2], radius)
            if has.any():
                legend["median_rel_error"] = float(np.median(rel[has]))
    depth_img = np.zeros((h, w, 3), np.uint8)
    if dense is not None:
        valid = dense > 0
        depth_img[valid] = _colour(dense[valid], lo, hi, cv2.COLORMAP_TURBO, reverse=True)
        legend["depth_pixels"] = int(valid.sum())
    return {"image": image, "lidar": lidar_img, "depth": depth_img, "error": err_img}, legend


def save_overlays(overlays: dict[str, np.ndarray], folder: Path | str, stem: str, max_width: int | None = None) -> dict:
    """Write each overlay as ``folder/<stem>_<kind>.png`` (downscaled to ``max_width``); returns kind -> path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for kind, img in overlays.items():
        if max_width and img.shape[1] > max_width:
            scale = max_width / img.shape[1]
            img = cv2.resize(img, (max_width, max(1, round(img.shape[0] * scale))), interpolation=cv2.INTER_AREA)
        path = folder / f"{stem}_{kind}.png"
        if not cv2.imwrite(str(path), img[..., ::-1]):
            raise InspectError(f"{path}: cannot write the overlay image (is the folder writable?)")
        paths[kind] = path
    return paths


_META_FIELDS = ("dataset", "split", "scene", "frame_index", "camera", "timestamp_us", "image_path", "width", "height")
_ALIGN_FIELDS = ("scale", "shift", "points", "residual", "degenerate")


def describe_row(row: dict[str, Any]) -> str:
    """Multi-line text: identity, alignment, metrics and verdict of a row (null metrics shown as '-')."""

    def fmt(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = [" ".join(f"{k}={fmt(row.get(k))}" for k in _META_FIELDS[:6]), f"  image_path: {row.get('image_path')}"]
    lines.append("  alignment: " + " ".join(f"{k}={fmt(row.get(k))}" for k in _ALIGN_FIELDS))
    lines.append("  metrics: " + " ".join(f"{name}={fmt(row.get(name))}" for name, _ in METRIC_COLUMNS))
    if row.get("error") is not None:
        verdict = f"ERROR: {row['error']}"
    elif row.get("accepted"):
        verdict = "accepted"
    else:
        verdict = (
            f"rejected: rules {', '.join(row.get('reasons') or []) or '-'}; "
            f"patterns {', '.join(row.get('patterns') or []) or '-'}"
        )
    lines.append(f"  verdict: {verdict}")
    return "\n".join(lines)


# --- points and PLY ------------------------------------------------------------------------------


@dataclass
class FramePoints:
    """Labelled points of one frame: xyz (N, 3) float64 in the reference ego frame, rgb (N, 3) uint8.

    ``counts[k]`` points come from ``cameras[k]`` (in that order); ``T_world_ref`` is the pose of
    the reference ego frame (the scene's first frame).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    cameras: list[str]
    counts: list[int]
    T_world_ref: np.ndarray


def _mat(values: Any, n: int, what: str) -> np.ndarray:
    if values is None or len(values) != n * n:
        raise InspectError(f"{what}: missing or malformed {n}x{n} matrix in the shard row")
    return np.asarray(values, dtype=np.float64).reshape(n, n)


def frame_points(
    out: Path | str | LabelSet, scene: str, frame: int | None = None, root: str | Path | None = None
) -> FramePoints:
    """All labelled pixels of one frame (all cameras) as coloured points; see the module docstring.

    ``frame`` defaults to the scene's first frame. Pixels are coloured by the image when it can be
    read (embedded or under the dataset root), otherwise grey.
    """
    labels = open_scene(out, scene)
    if root is None:
        root = labels.shard_meta(scene).get("root")
    if frame is None:
        frame = first_frame(labels, scene)
    cols = ["scene", "frame_index", "camera", "width", "height", "K", "distortion", "T_ego_cam", "T_world_ego"]
    cols += ["label_width", "label_height", "K_label"]
    rows = read_rows(labels, scene, frame=frame, columns=[*cols, "depth", "image_path", "image"])
    where = labels.shard_file(scene)
    if not rows:
        raise InspectError(f"{where}: scene {scene!r} has no frame {frame} (frames: {frames_of(labels, scene)})")
    try:
        T_ref_world = inv_T(labels.reference_pose(scene))
    except ReaderError as exc:
        raise InspectError(str(exc)) from None
    xyz_parts, rgb_parts, cameras, counts = [], [], [], []
    for row in rows:
        what = f"{where.name} frame {frame} camera {row['camera']}"
        depth = _decode(row.get("depth"), f"depth of {what}")
        if depth is None:  # rejected-as-degenerate or failed rows carry no dense label
            continue
        K = _mat(row["K"] if row.get("K_label") is None else row["K_label"], 3, f"{what} K")
        dist = None if row.get("distortion") is None else np.asarray(row["distortion"], np.float64)
        T_ref_cam = (
            T_ref_world
            @ _mat(row["T_world_ego"], 4, f"{what} T_world_ego")
            @ _mat(row["T_ego_cam"], 4, f"{what} T_ego_cam")
        )
        valid = depth > 0
        pts_cam = unproject_depth(depth, K, dist)[valid]  # row-major order of the valid pixels
        xyz_parts.append(pts_cam @ T_ref_cam[:3, :3].T + T_ref_cam[:3, 3])
        image, _ = row_image(row, root)
        if image is not None and image.shape[:2] != depth.shape:  # labels stored below the image size
            image = cv2.resize(image, depth.shape[::-1], interpolation=cv2.INTER_AREA)
        if image is not None and image.shape[:2] == depth.shape:
            rgb_parts.append(image[valid])
        else:
            rgb_parts.append(np.full((int(valid.sum()), 3), 160, np.uint8))
        cameras.append(row["camera"])
        counts.append(int(valid.sum()))
    xyz = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))
    rgb = np.concatenate(rgb_parts) if rgb_parts else np.zeros((0, 3), np.uint8)
    return FramePoints(xyz=xyz, rgb=rgb, cameras=cameras, counts=counts, T_world_ref=inv_T(T_ref_world))


def open3d_available() -> bool:
    """Whether open3d imports (it needs libusb-1.0 on Linux; a failing import is treated as absent)."""
    try:
        import open3d  # noqa: F401
    except Exception:  # noqa: BLE001 - ImportError or OSError from a missing system library
        return False
    return True


def write_ply(path: Path | str, xyz: np.ndarray, rgb: np.ndarray, backend: str = "auto") -> str:
    """Write a binary PLY point cloud; returns the backend used (``open3d`` or ``numpy``).

    ``backend``: ``auto`` (open3d when installed), ``open3d`` (error if missing) or ``numpy``.
    """
    path = Path(path)
    xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if xyz.shape[0] != rgb.shape[0]:
        raise ValueError(f"write_ply: {xyz.shape[0]} points but {rgb.shape[0]} colours")
    if backend not in ("auto", "open3d", "numpy"):
        raise ValueError(f"write_ply: backend must be auto, open3d or numpy, not {backend!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if backend == "open3d" or (backend == "auto" and open3d_available()):
        if not open3d_available():
            raise InspectError(f"open3d is not installed; {VIZ_HINT}")
        import open3d as o3d

        pcd = o3d.geometry.PointCloud()
        pcd.points = o3d.utility.Vector3dVector(xyz)
        pcd.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
        if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False, compressed=False):
            raise InspectError(f"{path}: open3d could not write the PLY (is the folder writable?)")
        return "open3d"
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by labelgen\n"
        f"element vertex {xyz.shape[0]}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.empty(xyz.shape[0], dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("rgb", "u1", (3,))])
    rec["x"], rec["y"], rec["z"], rec["rgb"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], rgb
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())
    return "numpy"


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def read_ply(path: Path | str) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertices of a binary little-endian PLY with scalar properties: (xyz float64, rgb uint8 or None)."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise InspectError(f"{path}: not a PLY file (no 'ply' magic / end_header)")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InspectError(f"{path}: only binary_little_endian PLY is supported")
    count, fields, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                count = int(parts[2])
            elif count:  # properties of later elements are not read
                break
        elif parts[:1] == ["property"] and in_vertex:
            if parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise InspectError(f"{path}: unsupported vertex property {line!r}")
            fields.append((parts[2], "<" + _PLY_TYPES[parts[1]]))
    rec = np.frombuffer(data, dtype=np.dtype(fields), count=count, offset=end + len(b"end_header\n"))
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    names = rec.dtype.names
    rgb = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1) if "red" in names else None
    return xyz, rgb


def view_points(xyz: np.ndarray, rgb: np.ndarray, title: str = "labelgen") -> None:
    """Open the open3d interactive viewer on the points (needs open3d and a display)."""
    if not open3d_available():
        raise InspectError(f"--view needs open3d; {VIZ_HINT}")
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(xyz, np.float64))
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, np.float64) / 255.0)
    o3d.visualization.draw_geometries([pcd], window_name=title)
