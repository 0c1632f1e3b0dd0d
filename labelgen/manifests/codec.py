"""Depth image codecs: how a depth map in metres becomes a blob of the ``depth`` / ``lidar_depth`` columns.

Public: :func:`encode_depth`, :func:`decode_depth`, :func:`sniff_codec`, :func:`codec_available`,
:func:`check_codec`, :func:`max_error`, :func:`encode_depth_png16`, :func:`decode_depth_png16`,
``CODECS``, ``DEFAULT_CODEC``, ``CODEC_IDS``, ``DEPTH_SCALE``, ``MAX_DEPTH_M``, :class:`CodecError`,
:class:`CodecUnavailableError`.

Every codec stores the same pixels: a depth ``d`` (metres) is kept where ``round(d * 256)`` lies in
``1..65535`` (``d`` in about ``[1/512, 255.996]`` m) and is 0 = "no value" elsewhere (0, NaN,
negative, deeper: dropped rather than clipped, so a stored value is never wrong). They differ in
bytes, speed, who can read them and the error bound:

============  ==============================================  ===========================  ================
codec         blob                                            error bound (vs the float)   needs
============  ==============================================  ===========================  ================
``png16``     PNG, 16-bit grey, ``round(d * 256)``            abs <= 1/512 m (1.95 mm)     OpenCV / Pillow
``jpegls``    JPEG-LS lossless of the same uint16             abs <= 1/512 m, same values  imagecodecs
``jpegxl``    JPEG-XL lossless (effort 1) of the same uint16  abs <= 1/512 m, same values  imagecodecs
``log16``     header (near, far) + PNG-16 of log-spaced q     rel <= 1e-4                  OpenCV
``lerc``      header + LERC2 of ``ln d``, max error 5e-4      rel <= 5.0e-4                imagecodecs
``jpegxl-log`` header + JPEG-XL lossless of ln d in steps      rel <= 1e-3 (0.1 %)          imagecodecs
              of ``LOG_STEP`` (~2e-3)
============  ==============================================  ===========================  ================

``png16`` (the default) is what any PNG reader opens: ``cv2.imdecode(blob, cv2.IMREAD_UNCHANGED) /
256``. ``jpegls`` and ``jpegxl`` decode to exactly the uint16 image ``png16`` stores, so converting
between the three is lossless. ``log16`` (the log-depth layout of DVGT's released labels):
``q = round((ln d - ln near) / (ln far - ln near) * 65534) + 1``, 0 = none, with ``near`` / ``far``
the smallest / largest stored depth of the image (float32, in the header), so its step is
``ln(far / near) / 65534`` in log depth: relative error <= ``ln(far / near) / 131068`` <= 9.0e-5 for
any two depths of the stored range. ``lerc`` stores ``ln d`` (float32) with LERC's bounded error
``LERC_LOG_ERROR`` = 5e-4 and a validity mask: relative error <= ``exp(5e-4) - 1`` (plus float32
rounding). Headers (little-endian): ``b"LGlog16\\0" <f4 near> <f4 far> PNG`` and ``b"LGlnlrc\\0"
<f4 max error> LERC2``; no non-default blob is a valid PNG, so a reader that knows only PNG-16
refuses it instead of misreading it.

``jpegxl-log``: ``q = round(ln(d / near) / step) + 1`` (0 = none) as uint16, JPEG-XL lossless at
effort ``LOGJXL_EFFORT`` (2); header ``b"LGlogjxl" <f8 near> <f8 step>`` (``near`` the image's
smallest stored depth, ``step = LOG_STEP = 2 ln(1.001) x 0.999``), so a stored depth is within
``exp(step / 2) - 1`` = 0.0999 % of the float (relative error <= ``LOG_REL_ERROR`` = 0.1 %, float32
rounding included); decoding is ``near * exp((q - 1) * step)``. It is the codec chosen by
measurement for small labels (``bench/codec.py``: 2.4-3.0x fewer bytes than ``png16`` on synthetic,
real and smooth labels), at a relative instead of an absolute bound: coarser than ``png16`` beyond
~2 m, finer below.

``png16`` blobs are written by labelgen itself when imagecodecs is installed (``PNG_WRITER``):
quantisation and the Paeth filter of every row in one numba pass, then libdeflate at level 1, a
standard PNG with exactly the pixels OpenCV would write, ~3x faster than ``cv2.imencode``; without
imagecodecs (or with ``PNG_WRITER = "opencv"``) OpenCV writes it.

:func:`decode_depth` decodes any of them: by the codec named (a shard records its columns' codecs
in its metadata) or, without one, by the blob's magic bytes (PNG ``\\x89PNG``, JPEG-LS ``\\xff\\xd8``,
JPEG-XL ``\\xff\\x0a`` or its ISO container, and the two headers above), so PNG-16 blobs written
before codecs were selectable decode as they always did.
"""

from __future__ import annotations

import math
import struct
import zlib
from typing import Any

import cv2
import numpy as np

from labelgen import _kernels
from labelgen.errors import CodecError
from labelgen.manifests.sparse_codec import SPARSE_CODEC, decode_sparse_dense, encode_sparse_dense

__all__ = [
    "CODECS",
    "DEFAULT_CODEC",
    "CODEC_IDS",
    "SPARSE_CODEC",
    "DEPTH_SCALE",
    "MAX_DEPTH_M",
    "LERC_LOG_ERROR",
    "encode_depth",
    "decode_depth",
    "sniff_codec",
    "codec_available",
    "check_codec",
    "max_error",
    "canonical_codec",
    "codec_units",
    "quantise_depth256",
    "encode_depth_png16",
    "decode_depth_png16",
    "CodecError",
    "CodecUnavailableError",
]

DEPTH_SCALE = 256.0
MAX_DEPTH_M = 65535.0 / DEPTH_SCALE

CODECS: tuple[str, ...] = ("png16", "jpegls", "jpegxl", "log16", "lerc", "jpegxl-log")
DEFAULT_CODEC = "png16"
# Descriptive ids (the shard metadata's legacy ``codec`` key uses the depth column's id); decode_depth
# accepts these as well as the short names.
CODEC_IDS: dict[str, str] = {
    "png16": "png16-depth256",
    "jpegls": "jpegls-depth256",
    "jpegxl": "jpegxl-depth256",
    "log16": "log16-png",
    "lerc": "lerc-logdepth",
    "jpegxl-log": "jpegxl-logdepth-rel1e-3",
}
_BY_ID = {v: k for k, v in CODEC_IDS.items()}
# The lidar_depth column's codec (labelgen.manifests.sparse_codec): the occupied pixels only. Not one
# of CODECS (it is no choice for the dense depth), but every function here knows it.
_NEEDS_IMAGECODECS = frozenset({"jpegls", "jpegxl", "lerc", "jpegxl-log"})

LOG16_MAGIC = b"LGlog16\x00"
LERC_MAGIC = b"LGlnlrc\x00"
LERC_LOG_ERROR = 5e-4  # max error of ln(depth): relative error <= exp(5e-4) - 1 = 0.05 %
LOGJXL_MAGIC = b"LGlogjxl"
# jpegxl-log: ln depth in steps of LOG_STEP, so a stored depth is within exp(LOG_STEP / 2) - 1 (0.0999 %)
# of the float that was encoded, under the 0.1 % (LOG_REL_ERROR) bound with room for float32 rounding.
LOG_REL_ERROR = 1e-3
LOG_STEP = 2.0 * math.log1p(LOG_REL_ERROR) * 0.999
LOGJXL_EFFORT = (
    2  # JPEG-XL effort of the payload: effort 1 misses 2x on synthetic labels (1.97x), 2 meets it (bench/codec.py)
)
_LOG16_STEPS = 65534  # q in 1..65535
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Who writes the dense PNG-16 images: "fast" (labelgen's own writer, Paeth rows + libdeflate, used when
# imagecodecs is installed) or "opencv" (cv2.imencode, always available). Both write the same pixels.
PNG_WRITER = "fast"
_JXL_CONTAINER = b"\x00\x00\x00\x0cJXL \r\n\x87\n"

# (max absolute error in metres, max relative error) against the float depth that was encoded.
_BOUNDS: dict[str, tuple[float, float]] = {
    "png16": (0.5 / DEPTH_SCALE, math.inf),
    "jpegls": (0.5 / DEPTH_SCALE, math.inf),
    "jpegxl": (0.5 / DEPTH_SCALE, math.inf),
    "log16": (math.inf, 1e-4),
    "lerc": (math.inf, math.expm1(LERC_LOG_ERROR) + 1e-6),
    "jpegxl-log": (math.inf, LOG_REL_ERROR),
    SPARSE_CODEC: (0.5 / DEPTH_SCALE, math.inf),
}


# CodecError lives in labelgen.errors (the sparse codec raises it too, without importing this module).


class CodecUnavailableError(CodecError):
    """The codec needs an optional package that is not installed."""


def canonical_codec(codec: str) -> str:
    """The short name of ``codec`` (a short name or a descriptive id)."""
    name = _BY_ID.get(codec, codec)
    if name == SPARSE_CODEC:
        return name
    if name not in CODECS:
        raise CodecError(f"unknown depth codec {codec!r}; known: {', '.join(CODECS)}")
    return name


def _imagecodecs(codec: str) -> Any:
    try:
        import imagecodecs
    except ImportError:
        raise CodecUnavailableError(
            f"depth codec {codec!r} needs the optional package imagecodecs: pip install 'labelgen[codecs]' "
            "(or pip install imagecodecs)"
        ) from None
    return imagecodecs


def codec_available(codec: str) -> bool:
    """Whether ``codec`` can encode and decode here (its optional package is installed)."""
    name = canonical_codec(codec)
    if name not in _NEEDS_IMAGECODECS:
        return True
    try:
        _imagecodecs(name)
    except CodecUnavailableError:
        return False
    return True


def check_codec(codec: str) -> str:
    """``codec``'s short name; raises :class:`CodecError` (unknown) or :class:`CodecUnavailableError`."""
    name = canonical_codec(codec)
    if name in _NEEDS_IMAGECODECS:
        _imagecodecs(name)
    return name


def max_error(codec: str) -> tuple[float, float]:
    """The documented bound of ``codec``: (max absolute error in metres, max relative error) of a
    stored pixel against the float depth that was encoded (``inf`` where the other one bounds it)."""
    return _BOUNDS[canonical_codec(codec)]


def codec_units(codec: str) -> str:
    """The ``units`` metadata entry of a depth column stored in ``codec``."""
    name = canonical_codec(codec)
    if name in ("png16", "jpegls", "jpegxl", SPARSE_CODEC):
        return f"m ({name}: value/256)"
    return f"m ({name}: see labelgen.manifests.codec)"


# -- shared quantisation ---------------------------------------------------------------------------
def quantise_depth256(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres -> uint16 ``round(d * 256)``, 0 where not representable (0, NaN, < 0, > 255.996)."""
    # float32 throughout: depth * 256 < 2**17 keeps 1/128 of a quantum of precision, and a
    # 1600x900 image takes a few ms instead of ~10 in float64. NaN fails both comparisons.
    q = np.asarray(depth_m, dtype=np.float32) * np.float32(DEPTH_SCALE)
    q = np.rint(q, out=q)
    q[~((q >= 0) & (q <= 65535))] = 0
    return q.astype(np.uint16)


def _valid(depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 depth and the mask of pixels every codec stores (exactly those png16 keeps)."""
    d = np.asarray(depth_m, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        q = np.rint(d * np.float32(DEPTH_SCALE))
        return d, (q >= 1) & (q <= 65535)


def _libdeflate() -> Any:
    """imagecodecs' libdeflate encoder when installed (the fast PNG writer's compressor), else None."""
    global _DEFLATE
    if _DEFLATE is None:
        try:
            import imagecodecs

            # a build of imagecodecs without libdeflate has the function but not the codec
            ok = bool(getattr(getattr(imagecodecs, "DEFLATE", None), "available", False))
            deflate_encode = imagecodecs.deflate_encode if ok else False
        except ImportError:
            deflate_encode = False
        _DEFLATE = deflate_encode
    return _DEFLATE or None


_DEFLATE: Any = None


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def _png16_fast(q: np.ndarray, deflate: Any, rows: np.ndarray | None = None) -> bytes:
    """A 16-bit grey PNG of ``q`` written here: every row Paeth-filtered (a numba pass), the scanlines
    compressed by libdeflate at level 1 (a zlib stream). The same pixels as OpenCV's PNG (any PNG
    reader decodes both to the same uint16 image); measured on 1600x900 depth labels ~2.5x faster
    than OpenCV's zlib level 1 with adaptive filters, and a few percent smaller."""
    h, w = q.shape
    if rows is None:
        rows = _kernels.png16_paeth_rows(np.ascontiguousarray(q, dtype=np.uint16))
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)  # 16-bit grey, deflate, adaptive filters, no interlace
    idat = bytes(deflate(rows, level=1))
    return _PNG_MAGIC + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def _png_encode(img: np.ndarray, sparse: bool) -> bytes:
    if not sparse and img.dtype == np.uint16 and img.ndim == 2 and img.size and PNG_WRITER == "fast":
        deflate = _libdeflate()
        if deflate is not None:
            return _png16_fast(img, deflate)
    # zlib's RLE strategy at level 1: on real 1600x900 labels ~3.5x faster than the default
    # (level 6: 86 ms -> 25 ms) for ~2% more bytes; any PNG decoder reads it.
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if sparse and hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.8
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:  # pragma: no cover - cv2 fails only on impossible input
        raise CodecError("PNG encoding of a depth image failed")
    return buf.tobytes()


def _png_decode_u16(blob: bytes | memoryview, what: str = "depth blob") -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED) if len(blob) else None
    if arr is None or arr.dtype != np.uint16 or arr.ndim != 2:
        raise CodecError(f"{what} is not a single-channel 16-bit PNG")
    return arr


# -- png16 -----------------------------------------------------------------------------------------
def encode_depth_png16(depth_m: np.ndarray, sparse: bool = False) -> bytes:
    """(H, W) depth in metres (0 or NaN = none) -> PNG-16 bytes.

    ``sparse=True`` for mostly-empty images (projected LiDAR): PNG's per-row prediction filters
    buy nothing there, and skipping them is ~2.7x faster at the same size.
    """
    d = np.asarray(depth_m)
    if not sparse and d.ndim == 2 and d.size and PNG_WRITER == "fast" and d.dtype == np.float32:
        deflate = _libdeflate()
        if deflate is not None:  # quantised and filtered in one pass (the same values)
            return _png16_fast(d, deflate, _kernels.png16_paeth_depth(np.ascontiguousarray(d), DEPTH_SCALE))
    return _png_encode(quantise_depth256(d), sparse)


def decode_depth_png16(blob: bytes) -> np.ndarray:
    """PNG-16 bytes -> (H, W) float32 metres, 0 = none."""
    return _png_decode_u16(blob).astype(np.float32) / np.float32(DEPTH_SCALE)


# -- log16 -----------------------------------------------------------------------------------------
def _encode_log16(depth_m: np.ndarray, sparse: bool) -> bytes:
    d, valid = _valid(depth_m)
    q = np.zeros(d.shape, np.uint16)
    near = far = 1.0
    if valid.any():
        v = d[valid]
        near, far = float(v.min()), float(v.max())
        lo, span = math.log(near), math.log(far) - math.log(near)
        if span > 0:
            # float64 logs: ln d - ln near must be exact to far better than a step (1.7e-4 at most)
            t = (np.log(v.astype(np.float64)) - lo) * (_LOG16_STEPS / span)
            q[valid] = (np.rint(t) + 1).astype(np.uint16)
        else:
            q[valid] = 1
    return LOG16_MAGIC + struct.pack("<ff", near, far) + _png_encode(q, sparse)


def _decode_log16(blob: bytes) -> np.ndarray:
    if len(blob) < 16:
        raise CodecError("log16 depth blob is shorter than its header")
    near, far = struct.unpack_from("<ff", blob, 8)
    if not (math.isfinite(near) and math.isfinite(far) and 0 < near <= far):
        raise CodecError(f"log16 depth blob has an invalid near/far ({near!r}, {far!r})")
    q = _png_decode_u16(memoryview(blob)[16:], "log16 depth payload")
    lo, span = math.log(near), math.log(far) - math.log(near)
    lut = np.exp(lo + np.arange(-1, 65535, dtype=np.float64) * (span / _LOG16_STEPS)).astype(np.float32)
    lut[0] = 0.0
    return lut[q]


# -- lerc ------------------------------------------------------------------------------------------
def _encode_lerc(depth_m: np.ndarray) -> bytes:
    ic = _imagecodecs("lerc")
    d, valid = _valid(depth_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        logd = np.where(valid, np.log(d), np.float32(0)).astype(np.float32)
    blob = ic.lerc_encode(logd, level=LERC_LOG_ERROR, masks=valid)
    return LERC_MAGIC + struct.pack("<f", LERC_LOG_ERROR) + bytes(blob)


def _decode_lerc(blob: bytes) -> np.ndarray:
    ic = _imagecodecs("lerc")
    if len(blob) < 12:
        raise CodecError("lerc depth blob is shorter than its header")
    try:
        logd, mask = ic.lerc_decode(memoryview(blob)[12:], masks=True)
    except Exception as exc:  # noqa: BLE001 - imagecodecs raises its own error classes
        raise CodecError(f"lerc depth payload does not decode ({exc})") from None
    if logd.ndim != 2:
        raise CodecError("lerc depth payload is not a single-band image")
    if mask is None:  # LERC leaves out the mask when every pixel is valid
        return np.exp(logd.astype(np.float32))
    mask = np.asarray(mask, bool)
    if mask.shape != logd.shape:
        raise CodecError("lerc depth payload's validity mask has another size than its image")
    out = np.zeros(logd.shape, np.float32)
    out[mask] = np.exp(logd[mask].astype(np.float32))
    return out


# -- jpegxl-log ------------------------------------------------------------------------------------
def _encode_logjxl(depth_m: np.ndarray) -> bytes:
    ic = _imagecodecs("jpegxl-log")
    d, valid = _valid(depth_m)
    q = np.zeros(d.shape, np.uint16)
    near = 1.0
    if valid.any():
        v = d[valid].astype(np.float64)
        near = float(v.min())
        # q - 1 = round(ln(d / near) / step): <= ln(65535 / 256 * 512) / step + 1 = 5,889 < 65,536
        q[valid] = (np.rint(np.log(v / near) * (1.0 / LOG_STEP)) + 1.0).astype(np.uint16)
    payload = ic.jpegxl_encode(q, lossless=True, effort=LOGJXL_EFFORT)
    return LOGJXL_MAGIC + struct.pack("<dd", near, LOG_STEP) + bytes(payload)


def _decode_logjxl(blob: bytes) -> np.ndarray:
    ic = _imagecodecs("jpegxl-log")
    if len(blob) < 24:
        raise CodecError("jpegxl-log depth blob is shorter than its header")
    near, step = struct.unpack_from("<dd", blob, 8)
    if not (math.isfinite(near) and near > 0 and math.isfinite(step) and step > 0):
        raise CodecError(f"jpegxl-log depth blob has an invalid near/step ({near!r}, {step!r})")
    try:
        q = ic.jpegxl_decode(memoryview(blob)[24:])
    except Exception as exc:  # noqa: BLE001 - imagecodecs raises its own error classes
        raise CodecError(f"jpegxl-log depth payload does not decode ({exc})") from None
    if q.dtype != np.uint16 or q.ndim != 2:
        raise CodecError("jpegxl-log depth payload is not a single-channel 16-bit image")
    top = int(q.max()) if q.size else 0
    lut = (near * np.exp(np.arange(-1, top, dtype=np.float64) * step)).astype(np.float32)
    lut[0] = 0.0
    return lut[q]


# -- JPEG-LS / JPEG-XL (lossless of the png16 values) ----------------------------------------------
def _encode_u16(depth_m: np.ndarray, codec: str) -> bytes:
    ic = _imagecodecs(codec)
    q = quantise_depth256(depth_m)
    if codec == "jpegls":
        return bytes(ic.jpegls_encode(q))
    return bytes(ic.jpegxl_encode(q, lossless=True, effort=1))


def _decode_u16(blob: bytes, codec: str) -> np.ndarray:
    ic = _imagecodecs(codec)
    try:
        arr = ic.jpegls_decode(blob) if codec == "jpegls" else ic.jpegxl_decode(blob)
    except Exception as exc:  # noqa: BLE001 - imagecodecs raises its own error classes
        raise CodecError(f"{codec} depth blob does not decode ({exc})") from None
    if arr.dtype != np.uint16 or arr.ndim != 2:
        raise CodecError(f"{codec} depth blob is not a single-channel 16-bit image")
    return arr.astype(np.float32) / np.float32(DEPTH_SCALE)


# -- dispatch --------------------------------------------------------------------------------------
def encode_depth(depth_m: np.ndarray, codec: str = DEFAULT_CODEC, sparse: bool = False) -> bytes:
    """(H, W) depth in metres (0 or NaN = none) -> blob of ``codec`` (see the module docstring).

    ``sparse=True`` hints a mostly-empty image (projected LiDAR); only the PNG-based codecs use it.
    """
    name = canonical_codec(codec)
    if name == "png16":
        return encode_depth_png16(depth_m, sparse)
    if name == SPARSE_CODEC:
        return encode_sparse_dense(depth_m)
    if name == "log16":
        return _encode_log16(depth_m, sparse)
    if name == "lerc":
        return _encode_lerc(depth_m)
    if name == "jpegxl-log":
        return _encode_logjxl(depth_m)
    return _encode_u16(depth_m, name)


def sniff_codec(blob: bytes | memoryview) -> str:
    """The codec of a blob by its magic bytes; raises :class:`CodecError` when none matches."""
    head = bytes(blob[:16])
    if head.startswith(_PNG_MAGIC):
        return "png16"
    if head.startswith(LOG16_MAGIC):
        return "log16"
    if head.startswith(LERC_MAGIC):
        return "lerc"
    if head.startswith(LOGJXL_MAGIC):
        return "jpegxl-log"
    if head.startswith(b"LGspu16\x00"):  # labelgen.manifests.sparse_codec.SPARSE_MAGIC
        return SPARSE_CODEC
    if head.startswith(b"\xff\xd8"):
        return "jpegls"
    if head.startswith(b"\xff\x0a") or head.startswith(_JXL_CONTAINER):
        return "jpegxl"
    raise CodecError(f"depth blob of {len(blob)} bytes matches no depth codec (starts {head[:8]!r})")


def decode_depth(blob: bytes, codec: str | None = None) -> np.ndarray:
    """Blob -> (H, W) float32 metres, 0 = none, for any codec of :data:`CODECS`.

    ``codec`` (a short name or a descriptive id, e.g. from a shard's ``codecs`` metadata) is checked
    against the blob's magic bytes; ``None`` takes the codec from them.
    """
    if blob is None or not len(blob):
        raise CodecError("depth blob is empty")
    found = sniff_codec(blob)
    if codec is not None and canonical_codec(codec) != found:
        raise CodecError(f"depth blob is {found} but its shard says {canonical_codec(codec)}")
    if found == "png16":
        return decode_depth_png16(blob)
    if found == "log16":
        return _decode_log16(bytes(blob))
    if found == "lerc":
        return _decode_lerc(bytes(blob))
    if found == "jpegxl-log":
        return _decode_logjxl(bytes(blob))
    if found == SPARSE_CODEC:
        return decode_sparse_dense(blob)
    return _decode_u16(bytes(blob), found)
