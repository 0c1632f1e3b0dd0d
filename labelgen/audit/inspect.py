"""``labelgen inspect``: one row's metadata and verdict, overlay images, and PLY export of a frame.

Public: :func:`open_scene`, :func:`find_shard`, :func:`read_rows`, :func:`first_frame`,
:func:`row_image`, :func:`render_overlays`, :func:`overlay_panels`, :func:`save_overlays`,
:func:`describe_row`, :func:`frame_points`, :func:`write_ply`, :func:`read_ply`, :func:`view_points`,
:func:`open3d_available`, :class:`InspectError`, :class:`FramePoints`, ``OVERLAY_KINDS``, ``VERDICTS``.

Rows are read through :class:`labelgen.reader.LabelSet` opened on the one scene: label columns
from its shard joined with its current verdict table, so the verdict shown (and the
``accepted``/``rejected``/``error`` selection) is the build's current one, and blobs are read
only for the rows shown (one row group's column chunk at a time).

Overlays (all (H, W, 3) uint8 RGB at the stored label size; colours from
:mod:`labelgen.audit.colormap`):

* ``image``: the camera image (grey when it cannot be read);
* ``lidar``: the sparse LiDAR depth as dots coloured by depth on the image (near = red, far = blue);
* ``depth``: the aligned dense depth, same colour scale as ``lidar``; magenta
  (:data:`~labelgen.audit.colormap.NO_LABEL`, a colour the depth map never uses) = no label;
* ``error``: ``|aligned - lidar| / lidar`` at the LiDAR pixels, as dots on the darkened image
  (0 = dark blue ... >= ``ERROR_CAP`` = yellow; magenta where the LiDAR point has no label under it).

The depth colour range of a row is :func:`labelgen.audit.colormap.depth_range` of its LiDAR depth
(the dense depth where it has no LiDAR): the 1st to 99th percentile, values outside drawn in the end
colours. :func:`overlay_panels` adds the colour bars (metres / %, with the no-label swatch) below the
``lidar``, ``depth`` and ``error`` panels; ``labelgen inspect --save`` and the audit report show
those panels.

PLY export: every labelled pixel of the *accepted* images of a frame (``include_rejected``: of the
rejected ones too), unprojected at its pixel centre with ``labelgen.geometry.unproject_depth`` (same
distortion model as the projection), moved to the reference frame of
:meth:`labelgen.reader.LabelSet.reference_pose` (the ego frame of the scene's first frame: its
keyframe ego pose ``frame_T_world_ego``, or where a shard lacks it the pose of the frame's first
camera row), coloured by the image. Points are written camera by camera in shard row order and,
within a camera, in row-major pixel order, so a consumer can split them back per camera with
:attr:`FramePoints.counts`. :func:`write_ply` writes binary little-endian ``float x y z`` (float32:
coordinates are relative to the scene's first ego frame, so float32 keeps well under a millimetre
within a few kilometres) and ``uchar red green blue``: 15 bytes a point after the header.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labelgen.audit import colormap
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
    "overlay_panels",
    "save_overlays",
    "describe_row",
    "frame_points",
    "write_ply",
    "ply_header",
    "ply_summary",
    "PLY_POINT_BYTES",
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
        if scene not in out.scenes:
            raise InspectError(f"scene {scene!r} is not in the build {out.out}; scenes: {_hint(out.scenes)}")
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
    lo, hi = colormap.depth_range(lidar, dense)
    has_lidar = lidar is not None and bool(np.any(lidar > 0))
    has_dense = dense is not None and bool(np.any(dense > 0))
    legend: dict[str, Any] = {
        "depth_range_m": (lo, hi),
        "depth_range_from": "lidar" if has_lidar else "depth" if has_dense else "fixed",
        "error_cap": ERROR_CAP,
        "lidar_pixels": 0,
        "no_label_rgb": colormap.NO_LABEL,
    }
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
        _paint_dots(lidar_img, rr, cc, colormap.colorize_depth(z, lo, hi), radius)
        if dense is not None:
            a = dense[rr, cc]
            has = a > 0
            rel = np.where(has, np.abs(a - z) / z, np.nan)
            rgb = colormap.colorize_error(rel, ERROR_CAP)  # NaN (no label under the point): magenta
            # Worst errors drawn last so they are never hidden under good ones.
            o2 = np.argsort(np.where(has, rel, -1.0), kind="stable")
            _paint_dots(err_img, rr[o2], cc[o2], rgb[o2], radius)
            if has.any():
                legend["median_rel_error"] = float(np.median(rel[has]))
    if dense is not None:
        depth_img = colormap.colorize_depth(dense, lo, hi)  # no label (0): magenta
        legend["depth_pixels"] = int((dense > 0).sum())
    else:  # no dense label at all (degenerate or failed row)
        depth_img = np.empty((h, w, 3), np.uint8)
        depth_img[:] = colormap.NO_LABEL
    return {"image": image, "lidar": lidar_img, "depth": depth_img, "error": err_img}, legend


def overlay_panels(
    overlays: dict[str, np.ndarray], legend: dict[str, Any], max_width: int | None = None, pad_image: bool = False
) -> dict[str, np.ndarray]:
    """The overlays as shown: downscaled to ``max_width`` and with a colour bar below each of
    ``lidar`` / ``depth`` (metres, the row's ``depth_range_m``) and ``error`` (0 to the cap, in %);
    the ``depth`` and ``error`` bars show the no-label swatch. ``image`` is left as it is, or with
    ``pad_image`` gets a blank strip as high as the bars (so panels side by side line up).

    The depth panel is resized with nearest-neighbour sampling (every pixel keeps a colour of the
    map or the no-label colour); the others with area averaging (dots stay visible).
    """
    lo, hi = legend.get("depth_range_m") or colormap.FIXED_DEPTH_RANGE_M
    cap = float(legend.get("error_cap", ERROR_CAP))
    out = {}
    for kind, img in overlays.items():
        if max_width and img.shape[1] > max_width:
            scale = max_width / img.shape[1]
            interp = cv2.INTER_NEAREST if kind == "depth" else cv2.INTER_AREA
            img = cv2.resize(img, (max_width, max(1, round(img.shape[0] * scale))), interpolation=interp)
        if kind == "lidar":
            img = colormap.add_colorbar(img, lo, hi, kind="depth", unit="m", no_label=None, title="depth")
        elif kind == "depth":
            img = colormap.add_colorbar(img, lo, hi, kind="depth", unit="m", title="depth")
        elif kind == "error":
            img = colormap.add_colorbar(img, 0.0, cap, kind="error", unit="%", title="error")
        elif kind == "image" and pad_image:
            bar_h = colormap.colorbar_strip(img.shape[1], lo, hi).shape[0]
            img = np.concatenate([img, np.full((bar_h, img.shape[1], 3), 255, np.uint8)], axis=0)
        out[kind] = img
    return out


def save_overlays(
    overlays: dict[str, np.ndarray],
    folder: Path | str,
    stem: str,
    max_width: int | None = None,
    legend: dict[str, Any] | None = None,
) -> dict:
    """Write each overlay as ``folder/<stem>_<kind>.png`` (downscaled to ``max_width``); returns kind -> path.

    With the ``legend`` of :func:`render_overlays`, the pictures are :func:`overlay_panels` (colour
    bars below the lidar, depth and error panels, so those PNGs are taller than the image).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if legend is not None:
        overlays = overlay_panels(overlays, legend, max_width)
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

    ``counts[k]`` points come from ``cameras[k]`` (in that order), whose current verdict is
    ``accepted[k]``; ``T_world_ref`` is the pose of the reference ego frame (the scene's first
    frame). ``rejected_left_out``: rejected images of the frame that were not exported (without
    ``include_rejected``); ``without_label``: images of the frame with no dense label (failed
    samples, and degenerate rejected ones when rejected images are included).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    cameras: list[str]
    counts: list[int]
    T_world_ref: np.ndarray
    accepted: list[bool] = field(default_factory=list)
    rejected_left_out: int = 0
    without_label: int = 0


def _mat(values: Any, n: int, what: str) -> np.ndarray:
    if values is None or len(values) != n * n:
        raise InspectError(f"{what}: missing or malformed {n}x{n} matrix in the shard row")
    return np.asarray(values, dtype=np.float64).reshape(n, n)


def frame_points(
    out: Path | str | LabelSet,
    scene: str,
    frame: int | None = None,
    root: str | Path | None = None,
    include_rejected: bool = False,
    progress: bool = False,
) -> FramePoints:
    """The labelled pixels of one frame's accepted images (``include_rejected``: of its rejected
    images too) as coloured points, all cameras; see the module docstring.

    ``frame`` defaults to the scene's first frame. Pixels are coloured by the image when it can be
    read (embedded or under the dataset root), otherwise grey. ``progress``: a tqdm bar over the
    images. Blobs of the images left out are not read.
    """
    from tqdm import tqdm

    labels = open_scene(out, scene)
    if root is None:
        root = labels.shard_meta(scene).get("root")
    if frame is None:
        frame = first_frame(labels, scene)
    where = labels.shard_file(scene)
    meta = [r for r in _scene_rows(labels, scene) if r["frame_index"] == frame]
    if not meta:
        raise InspectError(f"{where}: scene {scene!r} has no frame {frame} (frames: {frames_of(labels, scene)})")
    failed = sum(r["error"] is not None for r in meta)
    rejected_left_out = 0 if include_rejected else sum(not r["accepted"] and r["error"] is None for r in meta)
    cols = ["scene", "frame_index", "camera", "width", "height", "K", "distortion", "T_ego_cam", "T_world_ego"]
    cols += ["label_width", "label_height", "K_label", "accepted", "error"]
    verdict = None if include_rejected else "accepted"
    rows = read_rows(labels, scene, frame=frame, columns=[*cols, "depth", "image_path", "image"], verdict=verdict)
    rows = [r for r in rows if r["error"] is None]  # failed samples carry no label (counted in ``failed``)
    try:
        T_ref_world = inv_T(labels.reference_pose(scene))
    except ReaderError as exc:
        raise InspectError(str(exc)) from None
    xyz_parts, rgb_parts, cameras, counts, accepted = [], [], [], [], []
    without_label = failed
    bar = tqdm(rows, desc=f"ply {scene} frame {frame}", unit="image", disable=not progress, dynamic_ncols=True)
    for row in bar:
        what = f"{where.name} frame {frame} camera {row['camera']}"
        depth = _decode(row.get("depth"), f"depth of {what}")
        if depth is None:  # rejected-as-degenerate rows carry no dense label
            without_label += 1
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
        accepted.append(bool(row["accepted"]))
    xyz = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))
    rgb = np.concatenate(rgb_parts) if rgb_parts else np.zeros((0, 3), np.uint8)
    return FramePoints(
        xyz=xyz,
        rgb=rgb,
        cameras=cameras,
        counts=counts,
        T_world_ref=inv_T(T_ref_world),
        accepted=accepted,
        rejected_left_out=rejected_left_out,
        without_label=without_label,
    )


def open3d_available() -> bool:
    """Whether open3d imports (it needs libusb-1.0 on Linux; a failing import is treated as absent)."""
    try:
        import open3d  # noqa: F401
    except Exception:  # noqa: BLE001 - ImportError or OSError from a missing system library
        return False
    return True


PLY_POINT_BYTES = 15  # float32 x y z + uchar red green blue


def ply_header(n: int) -> bytes:
    """The header :func:`write_ply` writes for ``n`` points (binary little-endian, float xyz, uchar rgb)."""
    return (
        "ply\nformat binary_little_endian 1.0\ncomment written by labelgen\n"
        f"element vertex {int(n)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).encode("ascii")


def write_ply(path: Path | str, xyz: np.ndarray, rgb: np.ndarray) -> int:
    """Write a binary little-endian PLY point cloud (``float x y z``, ``uchar red green blue``);
    returns the file's size in bytes (``len(ply_header(n)) + 15 * n``).

    Coordinates are stored as float32 (see the module docstring); open3d reads the file.
    """
    path = Path(path)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if xyz.shape[0] != rgb.shape[0]:
        raise ValueError(f"write_ply: {xyz.shape[0]} points but {rgb.shape[0]} colours")
    if not np.all(np.isfinite(xyz)):
        raise InspectError(f"{path}: {int((~np.isfinite(xyz)).any(axis=1).sum())} points have non-finite coordinates")
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ply_header(xyz.shape[0])
    rec = np.empty(xyz.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "u1", (3,))])
    rec["x"], rec["y"], rec["z"], rec["rgb"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], rgb
    assert rec.dtype.itemsize == PLY_POINT_BYTES
    try:
        with open(path, "wb") as fh:
            fh.write(header)
            fh.write(rec.tobytes())
    except OSError as exc:
        raise InspectError(f"{path}: cannot write the PLY ({exc.strerror or exc}; is the folder writable?)") from None
    return len(header) + rec.nbytes


def _n(k: int, what: str) -> str:
    return f"{k} {what}" + ("" if k == 1 else "s")


def ply_summary(path: Path | str, pts: FramePoints, size: int, include_rejected: bool = False) -> str:
    """One line: the PLY written (points, images, cameras, size) and the images left out, and why."""
    n_rej = sum(not a for a in pts.accepted)
    cams = ", ".join(pts.cameras) or "none"
    which = (f"{n_rej} rejected" if n_rej else "none rejected") if include_rejected else "accepted"
    line = (
        f"ply: {path}: {pts.xyz.shape[0]:,} points from {_n(len(pts.cameras), 'image')} ({which}; {cams}), "
        f"float32 xyz, {size / 1e6:.1f} MB"
    )
    left = []
    if pts.rejected_left_out:
        left.append(f"{_n(pts.rejected_left_out, 'rejected image')} (--all to include)")
    if pts.without_label:
        left.append(f"{_n(pts.without_label, 'image')} without a label")
    return line + ("; left out: " + ", ".join(left) if left else "; nothing left out")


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
