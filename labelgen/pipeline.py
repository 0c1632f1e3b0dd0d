"""One scene through the whole chain: adapter -> projection -> model -> alignment -> filter -> rows.

Public: :func:`process_scene`, :func:`iter_scene_rows`, :func:`label_image`, :class:`PendingImage`,
:class:`SceneSettings`, :func:`decode_image`, :func:`align_depth`.

Every failure of one image (unreadable JPEG, broken LiDAR file, bad model output) becomes a row
with ``error`` set to a message naming the file; the rest of the scene is labelled. Only a
failure to enumerate the scene's frames fails the scene.

The LiDAR of an image stays sparse from the projection kernel on (a
:class:`~labelgen.geometry.SparseDepth`: ~0.3 % of a nuScenes image): alignment gathers the model
depth at those pixels and the LiDAR metrics read only them, and it is stored as its pixels
(``sparse-u16``, :mod:`labelgen.manifests.sparse_codec`; no dense LiDAR image is made). The model
is called through :func:`labelgen.depth.base.predict_checked` (batching, retries, output
validation); what the config decides is resolved once per scene (:class:`SceneSettings`).

Stored size (``[output] label_long_side``, :mod:`labelgen.resample`): alignment, metrics and verdicts
are computed at the image's full resolution; only what is stored -- the aligned depth and the LiDAR
pixels -- is resampled to the label size, once, right before encoding, and each row records that
size and its intrinsics (``label_width``, ``label_height``, ``K_label``).
"""

from __future__ import annotations

import functools
import os
import queue
import threading
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from labelgen import align
from labelgen.adapters import Adapter
from labelgen.config import Config
from labelgen.depth.base import DepthInput, DepthModel, DepthModelError, DepthOutput, batch_key, predict_checked
from labelgen.filters.metrics import compute_metrics, grey
from labelgen.geometry import ProjectionParams, SparseDepth, lidar_depth_sparse, sparse_depth_from_pixels
from labelgen.manifests.codec import DEFAULT_CODEC, SPARSE_CODEC, encode_depth, encode_depth_png16
from labelgen.manifests.records import Alignment, ImageGeometry, ImageIdentity, ImageRecord, LabelGeometry, Metrics
from labelgen.manifests.sparse_codec import encode_sparse
from labelgen.resample import aligned_depth, label_size, resample_depth, resample_sparse, scale_K
from labelgen.selfmask import apply_to_dense, apply_to_sparse, resolve_mode, scene_masks, synthetic_ego_body
from labelgen.types import Camera, Frame, Scene

__all__ = [
    "process_scene",
    "iter_scene_rows",
    "label_image",
    "PendingImage",
    "SceneSettings",
    "decode_image",
    "align_depth",
]

ProgressFn = Callable[[int], None]
_RELEASED: Any = object()


def _finish_threads() -> int:
    """Threads that align, filter and encode in parallel (LABELGEN_FINISH_THREADS overrides).

    At 1600x900 finishing costs ~50 ms of CPU per image with labels stored at 518 px and ~70-100 ms
    at full resolution (the metrics' split fits, the alignment and, at full size, the PNG-16 of the
    depth dominate; docs/scaling.md section 1; cv2 and the numba kernels release the GIL), so one
    thread caps a worker near 10-20 images/s; a GPU running MoGe-2 needs several. Default: CPUs - 1 (the model and prepare threads need some), between 1 and 4."""
    env = os.environ.get("LABELGEN_FINISH_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"LABELGEN_FINISH_THREADS must be a positive integer, got {env!r}") from None
    return max(1, min(4, (os.cpu_count() or 2) - 1))


@dataclass(frozen=True)
class SceneSettings:
    """What the config decides for every image of a scene, resolved once per scene."""

    projection: ProjectionParams
    align_method: str
    align_trunc: float | None
    align_min_points: int
    embed_images: bool
    depth_codec: str = DEFAULT_CODEC  # the dense label's codec (output.depth_codec)
    lidar_codec: str = SPARSE_CODEC  # the LiDAR label's codec (output.lidar_codec)
    label_long_side: int = 0  # stored label size (output.label_long_side; 0 = full resolution)

    @functools.cached_property
    def fit(self) -> Any:
        """The scene's alignment as ``fit(model_depth, lidar_depth)`` (:func:`labelgen.align.fitter`)."""
        return align.fitter(self.align_method, self.align_trunc, self.align_min_points)

    @classmethod
    def from_config(cls, cfg: Config | SceneSettings) -> SceneSettings:
        if isinstance(cfg, SceneSettings):
            return cfg
        return cls(
            projection=cfg.projection.params(),
            align_method=cfg.align.method,
            align_trunc=cfg.align.trunc or None,
            align_min_points=cfg.align.min_points,
            embed_images=bool(cfg.output.embed_images),
            depth_codec=cfg.output.depth_codec,
            lidar_codec=cfg.output.lidar_codec,
            label_long_side=int(cfg.output.label_long_side),
        )


@dataclass
class PendingImage:
    """An image whose inputs are ready and that waits for the model."""

    record: ImageRecord
    image: np.ndarray  # (H, W, 3) uint8 RGB
    lidar: SparseDepth  # the LiDAR pixels (row-major flat indices + float32 depths)
    camera: Camera
    self_mask: np.ndarray | None = None  # the camera's ego-body mask (True = body), or None

    def model_input(self) -> DepthInput:
        return DepthInput(image=self.image, K=np.asarray(self.camera.K), image_path=self.camera.image_path)

    @property
    def lidar_depth(self) -> np.ndarray:
        """The dense (H, W) float32 LiDAR image (0 = none), made on each access; the pipeline itself
        uses :attr:`lidar` only (and stores it sparse)."""
        return self.lidar.to_dense()


def decode_image(data: bytes, camera: Camera) -> np.ndarray:
    """Encoded bytes -> (H, W, 3) uint8 RGB; errors name the image and the problem."""
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if arr is None:
        raise ValueError(f"{camera.image_path}: image is empty or corrupt (cannot be decoded as JPEG/PNG)")
    if arr.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"{camera.image_path}: image is {arr.shape[1]}x{arr.shape[0]} but the dataset says {camera.width}x{camera.height}"
        )
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def _base_record(scene: Scene, frame: Frame, camera: Camera, label_long_side: int = 0) -> ImageRecord:
    identity = ImageIdentity(
        dataset=scene.dataset,
        split=scene.split,
        scene=scene.id,
        frame_index=int(frame.index),
        timestamp_us=int(camera.timestamp_us),
        camera=camera.name,
        image_path=camera.image_path,
    )
    geometry = ImageGeometry(
        width=int(camera.width),
        height=int(camera.height),
        K=camera.K,
        T_ego_cam=camera.T_ego_cam,
        T_world_ego=camera.T_world_ego,
        distortion=camera.distortion,
        frame_T_world_ego=frame.T_world_ego,
    )
    width, height = label_size(camera.width, camera.height, label_long_side)
    with np.errstate(invalid="ignore", over="ignore"):  # a non-finite placeholder K stays non-finite
        K_label = scale_K(camera.K, camera.width, camera.height, width, height)
    label = LabelGeometry(label_width=width, label_height=height, K_label=K_label)
    return ImageRecord(identity=identity, geometry=geometry, label_geometry=label)


def align_depth(
    model_depth: np.ndarray, mask: np.ndarray, lidar: SparseDepth | np.ndarray, cfg: Config | SceneSettings
) -> tuple[align.AlignResult, np.ndarray]:
    """Fit the model depth to the LiDAR on pixels where both exist.

    ``lidar``: the LiDAR pixels (or a dense (H, W) LiDAR image, 0 = none). The model depth and mask
    are gathered at the LiDAR pixels only, in row-major order (the order a dense boolean
    selector gives, so the fit is the same). Returns ``(AlignResult, used)`` with ``used`` the
    flat indices (``row * W + col``) of the pixels the fit used.
    """
    settings = SceneSettings.from_config(cfg)
    if not isinstance(lidar, SparseDepth):
        lidar = SparseDepth.from_dense(lidar)
    d_px = lidar.gather(model_depth)
    keep = lidar.gather(np.asarray(mask, dtype=bool))
    keep &= np.isfinite(d_px)
    d = d_px[keep]
    lid = lidar.depth[keep]
    res = align.fit(d, lid, settings.align_method, settings.align_trunc, settings.align_min_points)
    return res, lidar.lin[keep]


def label_image(
    pending: PendingImage, output: DepthOutput | DepthModelError, cfg: Config | SceneSettings
) -> ImageRecord:
    """Finish one image: align, measure, encode. Returns its record (verdicts are decided per
    scene from the metrics, by the same code that re-judges).

    ``output`` comes from :func:`labelgen.depth.base.predict_checked` (validated: float32 depth,
    bool mask of the image's size), or is the image's error."""
    rec = pending.record
    if isinstance(output, BaseException):
        rec.error = _message(output, pending.camera.image_path)
        return rec
    settings = SceneSettings.from_config(cfg)
    res, _ = align_depth(output.depth, output.mask, pending.lidar, settings)
    rec.alignment = Alignment.from_result(res)
    rec.mask_source = output.mask_source
    aligned = None
    if not res.degenerate:
        aligned = aligned_depth(output.depth, output.mask, res.scale, res.shift)  # full resolution
        if pending.self_mask is not None:  # no label on the ego vehicle's body
            aligned = apply_to_dense(aligned, pending.self_mask)
        rec.depth = encode_stored_depth(aligned, rec.label_geometry, settings.depth_codec)
    metrics = compute_metrics(
        # compute_metrics reads the image only through metrics.grey (exposure, sharpness): convert once
        grey(pending.image),
        pending.lidar,
        output.mask,
        aligned,
        model_depth=output.depth,
        alignment=res,
        fit=settings.fit,
        mask_source=output.mask_source,
    )
    rec.metrics = Metrics.from_mapping(metrics)
    return rec


def project_lidar(points: np.ndarray, camera: Camera, params: ProjectionParams) -> SparseDepth:
    """The LiDAR pixels of one camera: the compiled kernel, or the camera's own projector (e.g.
    Waymo's rolling shutter) followed by z-buffer and see-through removal."""
    if camera.projector is not None:  # dataset-specific camera model
        u, v, z, _ = camera.projector(points, params.min_depth_m)
        return sparse_depth_from_pixels(u, v, z, camera.width, camera.height, params)
    return lidar_depth_sparse(
        points, camera.K, camera.T_world_cam, camera.width, camera.height, camera.distortion, params
    )


def _prepare(
    scene: Scene,
    frame: Frame,
    camera: Camera,
    points: np.ndarray | None,
    lidar_error: str | None,
    settings: SceneSettings | Config,
    self_masks: dict[str, Any] | None = None,
) -> PendingImage | ImageRecord:
    """Read and project one camera; returns a PendingImage, or a finished error record.
    ``self_masks``: the scene's ego-body masks by camera (:mod:`labelgen.selfmask`); LiDAR pixels
    inside a camera's mask are dropped (and its dense label is zeroed there in :func:`label_image`)."""
    settings = SceneSettings.from_config(settings)
    rec = _base_record(scene, frame, camera, settings.label_long_side)
    if camera.error:  # bad calibration/pose record: an error row (its geometry is the identity placeholder)
        rec.error = camera.error
        return rec
    if lidar_error is not None:
        rec.error = lidar_error
        return rec
    try:
        data = camera.read_bytes()
        image = decode_image(data, camera)
    except Exception as exc:  # noqa: BLE001 - any failure of one image is recorded in its row
        rec.error = _message(exc, camera.image_path)
        return rec
    lidar = project_lidar(points, camera, settings.projection)  # full resolution: alignment, metrics
    sm = (self_masks or {}).get(camera.name)
    body = None if sm is None or sm.empty or sm.shape != (camera.height, camera.width) else sm.mask
    if body is not None:
        lidar = apply_to_sparse(lidar, body)
    rec.lidar_depth = encode_lidar(lidar, rec.label_geometry, settings.lidar_codec)
    if settings.embed_images:
        rec.image = bytes(data)
    return PendingImage(record=rec, image=image, lidar=lidar, camera=camera, self_mask=body)


def encode_stored_depth(aligned: np.ndarray, label: LabelGeometry, codec: str = DEFAULT_CODEC) -> bytes:
    """The ``depth`` blob: the full-resolution aligned depth resampled once to the label size
    (:func:`labelgen.resample.resample_depth`; unchanged at full resolution), in ``codec``."""
    height, width = aligned.shape
    return encode_depth(resample_depth(aligned, label.label_width or width, label.label_height or height), codec)


def encode_lidar(lidar: SparseDepth, label: LabelGeometry, codec: str = SPARSE_CODEC) -> bytes:
    """The ``lidar_depth`` blob: the LiDAR pixels re-projected to the label size (nearest return
    wins, :func:`labelgen.resample.resample_sparse`), as ``sparse-u16`` (or the dense PNG-16)."""
    stored = resample_sparse(lidar, label.label_width or lidar.width, label.label_height or lidar.height)
    if codec == SPARSE_CODEC:
        return encode_sparse(stored)
    with stored.dense_scratch() as dense:
        return encode_depth_png16(dense, sparse=True)


def _message(exc: BaseException, path: str) -> str:
    msg = str(exc) or type(exc).__name__
    return msg if path in msg else f"{path}: {msg}"


def _predict(model: DepthModel, batch: list[PendingImage]) -> list[DepthOutput | DepthModelError]:
    return predict_checked(model, [p.model_input() for p in batch])


def _label_batch(batch: list[PendingImage], outputs: Future, settings: SceneSettings) -> list[ImageRecord]:
    return [label_image(p, o, settings) for p, o in zip(batch, outputs.result())]


def _group_key(model: DepthModel, pending: PendingImage) -> Any:
    """The model's batch key of an image (what predict_checked batches by); an image whose key
    fails is grouped by its shape, and predict_checked records the failure in its row."""
    try:
        key = batch_key(model, pending.model_input())
        hash(key)
        return key
    except Exception:  # noqa: BLE001 - reported per image by predict_checked
        return ("shape", pending.image.shape)


class _ProducerFailed:
    """Carries an exception of the prepare thread (frame enumeration) to the consuming thread."""

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


_END = object()


def scene_self_masks(adapter: Adapter, scene: Scene, cfg: Config) -> dict[str, Any]:
    """The ego-body masks of a scene's cameras under ``[selfmask]`` (empty when off or when the
    dataset needs none); computed once per scene from a sample of its frames and cached."""
    mode = getattr(getattr(cfg, "selfmask", None), "mode", "off")
    if mode == "off":
        return {}
    mask_dir = cfg.selfmask.dir
    root = getattr(adapter, "root", None)
    body = synthetic_ego_body(root, scene.id) if root is not None else None
    if resolve_mode(mode, scene.dataset, mask_dir, body is not None) == []:
        return {}
    frames = list(adapter.frames(scene.id))
    return scene_masks(
        frames,
        scene_key=f"{scene.dataset}|{root}|{scene.id}",
        dataset=scene.dataset,
        mode=mode,
        mask_dir=mask_dir,
        scene=scene.id,
        body=body,
    )


def _produce(
    adapter: Adapter,
    scene: Scene,
    settings: SceneSettings,
    out: queue.Queue,
    stop: threading.Event,
    self_masks: dict[str, Any] | None = None,
) -> None:
    """Prepare thread: read, decode and project every camera of the scene, in order, into ``out``."""

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    try:
        for frame in adapter.frames(scene.id):
            points, lidar_error = None, None
            try:
                points = np.asarray(frame.load_points(), dtype=np.float64)
            except Exception as exc:  # noqa: BLE001 - a broken LiDAR file fails the frame's rows only
                lidar_error = str(exc) or type(exc).__name__
            for camera in frame.cameras:
                if not put(_prepare(scene, frame, camera, points, lidar_error, settings, self_masks)):
                    return
    except BaseException as exc:  # noqa: BLE001 - re-raised by the consumer, where the old code raised it
        put(_ProducerFailed(exc))
        return
    put(_END)


def iter_scene_rows(
    adapter: Adapter,
    scene: Scene,
    model: DepthModel,
    cfg: Config,
    progress: ProgressFn | None = None,
    self_masks: dict[str, Any] | None = None,
) -> Iterator[ImageRecord]:
    """Records of one scene in (frame, camera) order; model calls are batched across frames.

    Three stages overlap so the model (the GPU) never waits for the CPU work around it:

    1. a prepare thread reads, decodes and projects the next images into a bounded queue;
    2. a model thread runs :func:`~labelgen.depth.base.predict_checked` on one batch after another;
       a batch holds images of one :func:`~labelgen.depth.base.batch_key` (per-key pending lists),
       so mixed-size rigs (Waymo) still fill whole batches;
    3. finish threads align, filter and encode finished batches while the model runs the next
       (:func:`_finish_threads` of them; batches are collected in submission order).

    Rows come out in the same order and with the same values as a serial loop (every stage is a
    deterministic function of its image; only the timing changes). Memory stays bounded: the
    queue holds ``2 * batch_size`` prepared images, each size group fewer than ``batch_size``,
    and at most finish threads + 2 batches wait for the model or the finish threads.
    """
    batch_size = max(1, int(getattr(model, "batch_size", cfg.model.batch_size) or cfg.model.batch_size))
    settings = SceneSettings.from_config(cfg)
    prepared: queue.Queue = queue.Queue(maxsize=2 * batch_size)
    stop = threading.Event()
    producer = threading.Thread(
        target=_produce,
        args=(adapter, scene, settings, prepared, stop, self_masks),
        name="labelgen-prepare",
        daemon=True,
    )
    model_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="labelgen-model")
    n_finish = _finish_threads()
    finish_pool = ThreadPoolExecutor(max_workers=n_finish, thread_name_prefix="labelgen-finish")
    max_in_flight = n_finish + 2
    slots: list[ImageRecord | None] = []  # output order; None = not finished yet
    groups: dict[Any, list[tuple[int, PendingImage]]] = {}
    in_flight: deque[tuple[Future, list[int]]] = deque()
    emitted = 0

    def flush(key: Any) -> None:
        batch = groups.pop(key)
        images = [p for _, p in batch]
        predicted = model_pool.submit(_predict, model, images)
        # The model pool has one thread and runs batches FIFO; a finish thread labels batch k
        # (waiting for its prediction) while the model runs batch k + 1.
        in_flight.append((finish_pool.submit(_label_batch, images, predicted, settings), [s for s, _ in batch]))
        while len(in_flight) > max_in_flight:
            collect()

    def collect() -> None:
        done, idxs = in_flight.popleft()
        for slot, row in zip(idxs, done.result()):
            slots[slot] = row
        if progress:
            progress(len(idxs))

    producer.start()
    try:
        while True:
            item = prepared.get()
            if item is _END:
                break
            if isinstance(item, _ProducerFailed):
                raise item.exc
            slots.append(None)
            if isinstance(item, PendingImage):
                key = _group_key(model, item)
                groups.setdefault(key, []).append((len(slots) - 1, item))
                if len(groups[key]) >= batch_size:
                    flush(key)
            else:
                slots[-1] = item
                if progress:
                    progress(1)
            while in_flight and in_flight[0][0].done():
                collect()
            # Emit the finished prefix so memory stays bounded by a few batches, not a scene.
            while emitted < len(slots) and slots[emitted] is not None:
                yield slots[emitted]
                slots[emitted] = _RELEASED
                emitted += 1
        for key in sorted(groups, key=lambda k: groups[k][0][0]):  # partial batches, oldest first
            flush(key)
        while in_flight:
            collect()
        while emitted < len(slots):
            yield slots[emitted]
            slots[emitted] = _RELEASED
            emitted += 1
    finally:
        # Also reached when the consumer stops early (generator closed) or a stage raised.
        stop.set()
        producer.join()
        model_pool.shutdown(wait=True, cancel_futures=True)
        finish_pool.shutdown(wait=True, cancel_futures=True)


def process_scene(
    adapter: Adapter, scene: Scene, model: DepthModel, cfg: Config, progress: ProgressFn | None = None
) -> list[ImageRecord]:
    """All records of one scene (see :func:`iter_scene_rows`)."""
    return list(iter_scene_rows(adapter, scene, model, cfg, progress))
