"""One scene through the whole chain: adapter -> projection -> model -> alignment -> filter -> rows.

Public: :func:`process_scene`, :func:`label_image`, :class:`PendingImage`.

Every failure of one image (unreadable JPEG, broken LiDAR file, bad model output) becomes a row
with ``error`` set to a message naming the file; the rest of the scene is labelled. Only a
failure to enumerate the scene's frames fails the scene.
"""

from __future__ import annotations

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
from labelgen.depth.base import DepthInput, DepthModel, DepthModelError, DepthOutput, validate_output
from labelgen.filters.metrics import compute_metrics
from labelgen.geometry import lidar_depth_image, sparse_depth_from_pixels
from labelgen.manifests.codec import encode_depth_png16
from labelgen.manifests.records import Alignment, ImageGeometry, ImageIdentity, ImageRecord, Metrics
from labelgen.types import Camera, Frame, Scene

__all__ = ["process_scene", "label_image", "PendingImage", "decode_image", "align_depth"]

ProgressFn = Callable[[int], None]
_RELEASED: Any = object()


def _finish_threads() -> int:
    """Threads that align, filter and encode in parallel (LABELGEN_FINISH_THREADS overrides).

    At 1600x900 finishing costs ~50-110 ms of CPU per image (PNG-16 encoding dominates; cv2
    releases the GIL), so one thread caps a worker near 10 images/s; a GPU running MoGe-2 needs
    several. Default: CPUs - 1 (the model and prepare threads need some), between 1 and 4."""
    env = os.environ.get("LABELGEN_FINISH_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"LABELGEN_FINISH_THREADS must be a positive integer, got {env!r}") from None
    return max(1, min(4, (os.cpu_count() or 2) - 1))


@dataclass
class PendingImage:
    """An image whose inputs are ready and that waits for the model."""

    record: ImageRecord
    image: np.ndarray  # (H, W, 3) uint8 RGB
    lidar_depth: np.ndarray  # (H, W) float32, 0 = none
    camera: Camera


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


def _base_record(scene: Scene, frame: Frame, camera: Camera) -> ImageRecord:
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
        frame_T_world_ego=_frame_pose(frame),
    )
    return ImageRecord(identity=identity, geometry=geometry)


def _frame_pose(frame: Frame) -> Any:
    """The frame's keyframe (LiDAR) ego pose."""
    pose = getattr(frame, "T_world_ego", None)
    return pose if pose is not None else frame.meta.get("T_world_ego")


def align_depth(model_depth: np.ndarray, mask: np.ndarray, lidar_depth: np.ndarray, cfg: Config):
    """Fit the model depth to the LiDAR on pixels where both exist; returns (AlignResult, selector)."""
    sel = (lidar_depth > 0) & mask & np.isfinite(model_depth)
    d = model_depth[sel]
    lid = lidar_depth[sel]
    method = cfg.align.method
    if method == "roe":
        res = align.roe(d, lid, trunc=cfg.align.trunc or None, min_points=cfg.align.min_points)
    elif method == "scale_only":
        res = align.scale_only(d, lid)
    else:
        res = align.least_squares(d, lid)
    return res, sel


def label_image(pending: PendingImage, output: DepthOutput | DepthModelError, cfg: Config) -> ImageRecord:
    """Finish one image: validate the model output, align, measure, encode. Returns its record
    (verdicts are decided per scene from the metrics, by the same code that re-judges)."""
    rec = pending.record
    cam = pending.camera
    if isinstance(output, BaseException):
        rec.error = str(output)
        return rec
    try:
        out = validate_output(output, cam.height, cam.width, cam.image_path)
    except DepthModelError as exc:
        rec.error = str(exc)
        return rec
    res, _ = align_depth(out.depth, out.mask, pending.lidar_depth, cfg)
    rec.alignment = Alignment.from_result(res)
    aligned = None
    if not res.degenerate:
        aligned = np.where(out.mask, res.scale * out.depth + res.shift, 0.0).astype(np.float32)
        aligned[aligned <= 0] = 0.0
        rec.depth = encode_depth_png16(aligned)
    rec.metrics = Metrics.from_mapping(compute_metrics(pending.image, pending.lidar_depth, out.mask, aligned))
    return rec


def _prepare(
    scene: Scene, frame: Frame, camera: Camera, points: np.ndarray | None, lidar_error: str | None, cfg: Config
) -> PendingImage | ImageRecord:
    """Read and project one camera; returns a PendingImage, or a finished error record."""
    rec = _base_record(scene, frame, camera)
    if lidar_error is not None:
        rec.error = lidar_error
        return rec
    try:
        data = camera.read_bytes()
        image = decode_image(data, camera)
    except Exception as exc:  # noqa: BLE001 - any failure of one image is recorded in its row
        rec.error = _message(exc, camera.image_path)
        return rec
    params = cfg.projection.params()
    if camera.projector is not None:  # dataset-specific camera model (e.g. Waymo rolling shutter)
        u, v, z, _ = camera.projector(points, params.min_depth_m)
        lidar = sparse_depth_from_pixels(u, v, z, camera.width, camera.height, params).to_dense()
    else:
        lidar = lidar_depth_image(
            points, camera.K, camera.T_world_cam, camera.width, camera.height, camera.distortion, params
        )
    rec.lidar_depth = encode_depth_png16(lidar, sparse=True)
    if cfg.output.embed_images:
        rec.image = bytes(data)
    return PendingImage(record=rec, image=image, lidar_depth=lidar, camera=camera)


def _message(exc: BaseException, path: str) -> str:
    msg = str(exc) or type(exc).__name__
    return msg if path in msg else f"{path}: {msg}"


def _predict_batch(model: DepthModel, batch: list[PendingImage]) -> list[DepthOutput | DepthModelError]:
    """``model.predict`` on a batch; a batch that fails as a whole is retried image by image, so a
    single poisonous image only costs its own row (a DepthModelError naming it)."""
    inputs = [DepthInput(image=p.image, K=np.asarray(p.camera.K), image_path=p.camera.image_path) for p in batch]
    try:
        outputs = model.predict(inputs)
        if len(outputs) != len(batch):
            raise DepthModelError(f"model returned {len(outputs)} outputs for a batch of {len(batch)} images")
    except Exception as exc:  # noqa: BLE001 - a failing batch is retried image by image
        if len(batch) == 1:
            return [DepthModelError(_message(exc, batch[0].camera.image_path))]
        outs: list[DepthOutput | DepthModelError] = []
        for p in batch:
            outs.extend(_predict_batch(model, [p]))
        return outs
    return list(outputs)


def _label_batch(batch: list[PendingImage], outputs: Future, cfg: Config) -> list[ImageRecord]:
    return [label_image(p, o, cfg) for p, o in zip(batch, outputs.result())]


class _ProducerFailed:
    """Carries an exception of the prepare thread (frame enumeration) to the consuming thread."""

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


_END = object()


def _produce(adapter: Adapter, scene: Scene, cfg: Config, out: queue.Queue, stop: threading.Event) -> None:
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
                if not put(_prepare(scene, frame, camera, points, lidar_error, cfg)):
                    return
    except BaseException as exc:  # noqa: BLE001 - re-raised by the consumer, where the old code raised it
        put(_ProducerFailed(exc))
        return
    put(_END)


def iter_scene_rows(
    adapter: Adapter, scene: Scene, model: DepthModel, cfg: Config, progress: ProgressFn | None = None
) -> Iterator[ImageRecord]:
    """Records of one scene in (frame, camera) order; model calls are batched across frames.

    Three stages overlap so the model (the GPU) never waits for the CPU work around it:

    1. a prepare thread reads, decodes and projects the next images into a bounded queue;
    2. a model thread runs ``predict`` on one batch after another; a batch holds images of one
       size (per-size pending lists), so mixed-size rigs (Waymo) still fill whole batches;
    3. finish threads align, filter and encode finished batches while the model runs the next
       (:func:`_finish_threads` of them; batches are collected in submission order).

    Rows come out in the same order and with the same values as a serial loop (every stage is a
    deterministic function of its image; only the timing changes). Memory stays bounded: the
    queue holds ``2 * batch_size`` prepared images, each size group fewer than ``batch_size``,
    and at most finish threads + 2 batches wait for the model or the finish threads.
    """
    batch_size = max(1, int(getattr(model, "batch_size", cfg.model.batch_size) or cfg.model.batch_size))
    prepared: queue.Queue = queue.Queue(maxsize=2 * batch_size)
    stop = threading.Event()
    producer = threading.Thread(
        target=_produce, args=(adapter, scene, cfg, prepared, stop), name="labelgen-prepare", daemon=True
    )
    model_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="labelgen-model")
    n_finish = _finish_threads()
    finish_pool = ThreadPoolExecutor(max_workers=n_finish, thread_name_prefix="labelgen-finish")
    max_in_flight = n_finish + 2
    slots: list[ImageRecord | None] = []  # output order; None = not finished yet
    groups: dict[tuple[int, ...], list[tuple[int, PendingImage]]] = {}
    in_flight: deque[tuple[Future, list[int]]] = deque()
    emitted = 0

    def flush(key: tuple[int, ...]) -> None:
        batch = groups.pop(key)
        images = [p for _, p in batch]
        predicted = model_pool.submit(_predict_batch, model, images)
        # The model pool has one thread and runs batches FIFO; a finish thread labels batch k
        # (waiting for its prediction) while the model runs batch k + 1.
        in_flight.append((finish_pool.submit(_label_batch, images, predicted, cfg), [s for s, _ in batch]))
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
                key = item.image.shape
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
