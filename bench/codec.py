"""Depth codecs on the same labels: bytes per pixel, encode / decode ms, error in metres and relative.

Label sets (every codec encodes the same float32 maps; errors are against those floats, on the
pixels every codec stores, see ``labelgen.manifests.codec``):

* ``synthetic``: the aligned dense labels of a 1600x900 synthetic world (1 scene x 1 sample x 6
  cameras, no injected failures) through the ``sim`` model, as the pipeline makes them;
* ``real``: the aligned dense labels of the real nuScenes sample (``--root``, or
  ``$LABELGEN_REAL_SAMPLES/nuscenes``) through the tiny analytic ONNX model of
  ``tests/tiny_models.py`` (dynamic, 518 px long side, bilinear upsampling: depth from brightness);
* ``smooth``: the synthetic labels downsampled to 518x292 and bicubic-upsampled back to
  1600x900, the smooth output of a real network (MoGe-2 predicts at about that size);
* ``lidar``: the projected sparse LiDAR images of both worlds (``lidar_depth``).

Codecs: those of ``output.depth_codec`` (png16, jpegls, jpegxl, log16, lerc, jpegxl-log), the ``lidar_depth``
column's ``sparse-u16`` (``output.lidar_codec``: the occupied pixels only), plus reference
variants that are not options: ``png16-cv2`` (the same PNG-16 as OpenCV writes it, which labelgen
did before its own writer), ``png16-l6`` (zlib level 6, no RLE strategy), ``png16-d6``
(labelgen's writer at libdeflate level 6 instead of 1), ``lerc-abs`` (LERC
on metres with the png16 bound, max error 1/512 m), ``log16-jls`` (the log16 layout with a
JPEG-LS payload instead of PNG), ``jpegxl-e3`` / ``jpegxl-e7`` (JPEG-XL lossless of the png16
values at efforts 3 and 7), ``log-jls`` (the ``jpegxl-log`` values, ln depth in steps of ~2e-3,
with a JPEG-LS payload) and ``jpegxl-log-e1`` / ``jpegxl-log-e3`` (``jpegxl-log``, whose payload is
JPEG-XL lossless at effort 2, at efforts 1 and 3).

    .venv/bin/python bench/codec.py                       # all sets, best of 3 per image
    .venv/bin/python bench/codec.py --root PATH/TO/nuscenes --repeat 5
    .venv/bin/python bench/codec.py --quick               # 320x180, 1 repeat (smoke run)
    .venv/bin/python bench/codec.py --label-long-side 518 # the labels as stored at 518 px (518x291)

``--label-long-side N`` measures every set as ``[output] label_long_side = N`` stores it: the dense
labels through the pipeline's resampler (``labelgen.resample.resample_depth``: majority-valid
footprint, nearest valid source pixel) and the LiDAR images through ``resample_sparse`` (nearest
return per target pixel). The smooth set is made at full size first, then resampled.

Without imagecodecs the codecs that need it are listed as skipped. A missing real sample skips
the ``real`` set (said so).
"""

from __future__ import annotations

import argparse
import math
import os
import struct
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from labelgen.manifests import codec as C  # noqa: E402

Encoder = Callable[[np.ndarray, bool], bytes]
Decoder = Callable[[bytes], np.ndarray]


# -- reference variants (not options) --------------------------------------------------------------
def _png_l6(depth: np.ndarray, sparse: bool) -> bytes:
    return cv2.imencode(".png", C.quantise_depth256(depth), [cv2.IMWRITE_PNG_COMPRESSION, 6])[1].tobytes()


def _lerc_abs(depth: np.ndarray, sparse: bool) -> bytes:
    import imagecodecs

    d, valid = C._valid(depth)
    return bytes(imagecodecs.lerc_encode(np.where(valid, d, 0).astype(np.float32), level=0.5 / 256, masks=valid))


def _lerc_abs_decode(blob: bytes) -> np.ndarray:
    import imagecodecs

    d, mask = imagecodecs.lerc_decode(blob, masks=True)
    return d.astype(np.float32) if mask is None else np.where(mask, d, 0).astype(np.float32)


def _log16_jls(depth: np.ndarray, sparse: bool) -> bytes:
    import imagecodecs

    blob = C.encode_depth(depth, "log16")
    q = C._png_decode_u16(memoryview(blob)[16:])
    return blob[:16] + bytes(imagecodecs.jpegls_encode(q))


def _log16_jls_decode(blob: bytes) -> np.ndarray:
    import imagecodecs

    near, far = struct.unpack_from("<ff", blob, 8)
    q = imagecodecs.jpegls_decode(blob[16:])
    lo, span = math.log(near), math.log(far) - math.log(near)
    lut = np.exp(lo + np.arange(-1, 65535, dtype=np.float64) * (span / 65534)).astype(np.float32)
    lut[0] = 0
    return lut[q]


def _jxl(effort: int) -> Encoder:
    def enc(depth: np.ndarray, sparse: bool) -> bytes:
        import imagecodecs

        return bytes(imagecodecs.jpegxl_encode(C.quantise_depth256(depth), lossless=True, effort=effort))

    return enc


def _logjxl_effort(effort: int) -> Encoder:
    """``jpegxl-log`` with another JPEG-XL effort (the same values; decoded by ``decode_depth``)."""

    def enc(depth: np.ndarray, sparse: bool) -> bytes:
        with mock.patch.object(C, "LOGJXL_EFFORT", effort):
            return C.encode_depth(depth, "jpegxl-log")

    return enc


def _png16_opencv(depth: np.ndarray, sparse: bool) -> bytes:
    """``png16`` as OpenCV writes it (``PNG_WRITER = "opencv"``: the writer before labelgen's own)."""
    with mock.patch.object(C, "PNG_WRITER", "opencv"):
        return C.encode_depth(depth, "png16", sparse=sparse)


def _png16_deflate(level: int) -> Encoder:
    """``png16`` as labelgen writes it (Paeth rows, libdeflate) at another libdeflate level than 1."""

    def enc(depth: np.ndarray, sparse: bool) -> bytes:
        import imagecodecs

        def deflate(rows: np.ndarray, **_: object) -> bytes:  # the writer asks for level 1
            return imagecodecs.deflate_encode(rows, level=level)

        with mock.patch.object(C, "_libdeflate", lambda: deflate):
            return C.encode_depth(depth, "png16", sparse=sparse)

    return enc


def _log_jls(depth: np.ndarray, sparse: bool) -> bytes:
    """The ``jpegxl-log`` values (ln depth in steps of ``LOG_STEP``) with a JPEG-LS payload."""
    import imagecodecs

    blob = C.encode_depth(depth, "jpegxl-log")
    q = imagecodecs.jpegxl_decode(memoryview(blob)[24:])
    return blob[:24] + bytes(imagecodecs.jpegls_encode(q))


def _log_jls_decode(blob: bytes) -> np.ndarray:
    import imagecodecs

    near, step = struct.unpack_from("<dd", blob, 8)
    q = imagecodecs.jpegls_decode(blob[24:])
    lut = (near * np.exp(np.arange(-1, int(q.max()), dtype=np.float64) * step)).astype(np.float32)
    lut[0] = 0
    return lut[q]


def codecs(names: list[str] | None) -> dict[str, tuple[Encoder, Decoder, bool]]:
    """name -> (encode, decode, available)."""
    have_ic = C.codec_available("jpegls")
    out: dict[str, tuple[Encoder, Decoder, bool]] = {}
    for name in C.CODECS:
        out[name] = (
            lambda d, s, n=name: C.encode_depth(d, n, sparse=s),
            lambda b, n=name: C.decode_depth(b, n),
            C.codec_available(name),
        )
    sparse = getattr(C, "SPARSE_CODEC", None)  # the lidar_depth column's own codec (output.lidar_codec)
    if sparse:
        out[sparse] = (lambda d, s: C.encode_depth(d, sparse), lambda b: C.decode_depth(b, sparse), True)
    out["png16-cv2"] = (_png16_opencv, C.decode_depth_png16, True)
    out["png16-l6"] = (_png_l6, C.decode_depth_png16, True)
    out["png16-d6"] = (_png16_deflate(6), C.decode_depth_png16, have_ic)
    out["lerc-abs"] = (_lerc_abs, _lerc_abs_decode, have_ic)
    out["log16-jls"] = (_log16_jls, _log16_jls_decode, have_ic)
    out["jpegxl-e3"] = (_jxl(3), lambda b: C.decode_depth(b, "jpegxl"), have_ic)
    out["jpegxl-e7"] = (_jxl(7), lambda b: C.decode_depth(b, "jpegxl"), have_ic)
    out["log-jls"] = (_log_jls, _log_jls_decode, have_ic)
    out["jpegxl-log-e1"] = (_logjxl_effort(1), lambda b: C.decode_depth(b, "jpegxl-log"), have_ic)
    out["jpegxl-log-e3"] = (_logjxl_effort(3), lambda b: C.decode_depth(b, "jpegxl-log"), have_ic)
    return {k: v for k, v in out.items() if not names or k in names}


# -- label sets -------------------------------------------------------------------------------------
def _labels(root: Path, model, limit: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(aligned dense labels, dense LiDAR images) of up to ``limit`` images of the first scene's
    first frames, as the pipeline makes them (prepare -> model -> ROE alignment)."""
    from labelgen.adapters.nuscenes import NuScenesAdapter
    from labelgen.config import Config
    from labelgen.depth.base import predict_checked
    from labelgen.pipeline import PendingImage, _prepare, align_depth

    cfg = Config()
    adapter = NuScenesAdapter(root)
    dense, lidar = [], []
    for scene in adapter.scenes():
        for frame in adapter.frames(scene.id):
            points = np.asarray(frame.load_points(), np.float64)
            pend = [_prepare(scene, frame, cam, points, None, cfg) for cam in frame.cameras]
            pend = [p for p in pend if isinstance(p, PendingImage)]
            for p, out in zip(pend, predict_checked(model, [p.model_input() for p in pend])):
                if isinstance(out, BaseException):
                    continue
                res, _ = align_depth(out.depth, out.mask, p.lidar, cfg)
                lidar.append(p.lidar.to_dense())
                if res.degenerate:
                    continue
                a = np.where(out.mask, res.scale * out.depth + res.shift, 0.0).astype(np.float32)
                a[a <= 0] = 0.0
                dense.append(a)
                if len(dense) >= limit:
                    return dense, lidar
    return dense, lidar


def synthetic_set(work: Path, width: int, height: int, limit: int):
    from labelgen.depth.sim import SimModel
    from labelgen.synthetic import generate_world

    world = work / "world"
    if not (world / "truth").is_dir():
        generate_world(work, scenes=1, samples=1, seed=0, inject=False, width=width, height=height)
    return _labels(world, SimModel(str(world)), limit)


def real_set(root: Path, work: Path, limit: int):
    sys.path.insert(0, str(REPO / "tests"))
    from tiny_models import make_onnx_depth_model

    from labelgen.depth.onnx_backend import OnnxDepthModel

    model = OnnxDepthModel(make_onnx_depth_model(work / "tiny.onnx", dynamic=True), batch_size=6)
    return _labels(root, model, limit)


def smooth_set(labels: list[np.ndarray], low: tuple[int, int]) -> list[np.ndarray]:
    """Each label at ``low`` (w, h) (area average of the valid pixels), bicubic back to full size;
    valid where the label was (a network's mask is upsampled by nearest)."""
    out = []
    for d in labels:
        h, w = d.shape
        valid = (d > 0).astype(np.float32)
        wsum = cv2.resize(valid, low, interpolation=cv2.INTER_AREA)
        small = cv2.resize(d, low, interpolation=cv2.INTER_AREA) / np.maximum(wsum, 1e-6)
        up = cv2.resize(small.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        out.append(np.where((d > 0) & (up > 0), up, 0).astype(np.float32))
    return out


# -- measurement ------------------------------------------------------------------------------------
def stored_at(maps: list[np.ndarray], long_side: int, sparse: bool) -> list[np.ndarray]:
    """``maps`` as ``[output] label_long_side = long_side`` stores them (the pipeline's resamplers;
    0 or a side at or above the image's: unchanged)."""
    from labelgen.geometry import SparseDepth
    from labelgen.resample import label_size, resample_depth, resample_sparse

    out = []
    for d in maps:
        h, w = d.shape
        size = label_size(w, h, long_side)
        if sparse:
            out.append(resample_sparse(SparseDepth.from_dense(d), *size).to_dense())
        else:
            out.append(resample_depth(d, *size))
    return out


def measure(maps: list[np.ndarray], enc: Encoder, dec: Decoder, repeat: int, sparse: bool) -> dict[str, float]:
    nbytes = pixels = 0
    t_enc = t_dec = 0.0
    max_abs = sum_abs = max_rel = sum_rel = 0.0
    n_valid = mismatched = 0
    clock = time.perf_counter
    for d in maps:
        best_e = best_d = math.inf
        for _ in range(repeat):
            t0 = clock()
            blob = enc(d, sparse)
            t1 = clock()
            back = dec(blob)
            t2 = clock()
            best_e, best_d = min(best_e, t1 - t0), min(best_d, t2 - t1)
        t_enc += best_e
        t_dec += best_d
        nbytes += len(blob)
        pixels += d.size
        keep = C.quantise_depth256(d) > 0  # the pixels every codec stores
        mismatched += int(np.count_nonzero(keep != (back > 0)))
        if keep.any():
            ref = d[keep].astype(np.float64)
            err = np.abs(back[keep].astype(np.float64) - ref)
            rel = err / ref
            max_abs, max_rel = max(max_abs, float(err.max())), max(max_rel, float(rel.max()))
            sum_abs += float(err.sum())
            sum_rel += float(rel.sum())
            n_valid += int(keep.sum())
    n = max(len(maps), 1)
    return {
        "bpp": nbytes / max(pixels, 1),
        "kib": nbytes / n / 1024,
        "enc_ms": 1e3 * t_enc / n,
        "dec_ms": 1e3 * t_dec / n,
        "max_abs_mm": 1e3 * max_abs,
        "mean_abs_mm": 1e3 * sum_abs / max(n_valid, 1),
        "max_rel": max_rel,
        "mean_rel": sum_rel / max(n_valid, 1),
        "mismatched": mismatched,
    }


def print_table(title: str, maps: list[np.ndarray], table: dict[str, tuple], repeat: int, sparse: bool) -> None:
    if not maps:
        print(f"\n{title}: no images")
        return
    h, w = maps[0].shape
    cover = np.mean([np.mean(C.quantise_depth256(d) > 0) for d in maps])
    print(f"\n{title}: {len(maps)} images {w}x{h}, {100 * cover:.1f} % of pixels with depth, best of {repeat}")
    head = (
        f"{'codec':<13} {'B/px':>6} {'KiB/img':>8} {'vs png16':>8} {'enc ms':>7} {'dec ms':>7} "
        f"{'max mm':>7} {'mean mm':>7} {'max rel':>8} {'mean rel':>8}"
    )
    print(head)
    print("-" * len(head))
    base = None
    for name, (enc, dec, ok) in table.items():
        if not ok:
            print(f"{name:<13} skipped (needs imagecodecs: pip install 'labelgen[codecs]')")
            continue
        r = measure(maps, enc, dec, repeat, sparse)
        if name == "png16":
            base = r["bpp"]
        ratio = f"{base / r['bpp']:.2f}x" if base else "-"
        line = (
            f"{name:<13} {r['bpp']:6.3f} {r['kib']:8.1f} {ratio:>8} {r['enc_ms']:7.1f} {r['dec_ms']:7.1f} "
            f"{r['max_abs_mm']:7.2f} {r['mean_abs_mm']:7.3f} {r['max_rel']:8.1e} {r['mean_rel']:8.1e}"
        )
        if r["mismatched"]:
            line += f"  ({r['mismatched']} pixels with other validity!)"
        print(line, flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", help="real nuScenes sample (default: $LABELGEN_REAL_SAMPLES/nuscenes)")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--images", type=int, default=6, help="images per set")
    ap.add_argument("--repeat", type=int, default=3, help="encode/decode each image this often; the best counts")
    ap.add_argument("--codecs", nargs="*", help="only these codecs")
    ap.add_argument("--sets", nargs="*", default=["synthetic", "real", "smooth", "lidar"])
    ap.add_argument("--work", help="keep the synthetic world here (reused by later runs)")
    ap.add_argument("--quick", action="store_true", help="320x180 synthetic world, 2 images, 1 repeat")
    ap.add_argument(
        "--label-long-side",
        type=int,
        default=0,
        help="measure the labels as [output] label_long_side = N stores them (0: full size)",
    )
    args = ap.parse_args()
    if args.quick:
        args.width, args.height, args.images, args.repeat = 320, 180, 2, 1
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-codec-"))
    work.mkdir(parents=True, exist_ok=True)
    root = args.root or (
        str(Path(os.environ["LABELGEN_REAL_SAMPLES"]) / "nuscenes") if os.environ.get("LABELGEN_REAL_SAMPLES") else None
    )
    table = codecs(args.codecs)
    print(f"codecs: {', '.join(table)}; machine: {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")

    syn, syn_lidar = synthetic_set(work / f"synthetic-{args.width}x{args.height}", args.width, args.height, args.images)
    real, real_lidar = [], []
    if "real" in args.sets or "lidar" in args.sets:
        if root and (Path(root) / "v1.0-mini").is_dir():
            real, real_lidar = real_set(Path(root), work, args.images)
        elif "real" in args.sets:
            print(f"\nreal: skipped (no nuScenes sample at {root!r}; pass --root or set LABELGEN_REAL_SAMPLES)")
    low = (518, round(518 * args.height / args.width)) if args.width > 518 else (args.width // 3, args.height // 3)
    n = args.label_long_side
    at = f", stored at long side {n}" if n else ""

    def show(title: str, maps: list[np.ndarray], sparse: bool = False) -> None:
        print_table(title + at, stored_at(maps, n, sparse) if n else maps, table, args.repeat, sparse)

    if "synthetic" in args.sets:
        show("synthetic (sim model, aligned)", syn)
    if "real" in args.sets and real:
        show("real nuScenes (tiny ONNX model, aligned)", real)
    if "smooth" in args.sets:
        show(f"smooth (synthetic labels at {low[0]}x{low[1]}, bicubic up)", smooth_set(syn, low))
    if "lidar" in args.sets:
        show(
            "lidar_depth (projected sparse LiDAR, synthetic + real)", (syn_lidar + real_lidar)[: 2 * args.images], True
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
