"""The ``sparse-u16`` codec of the ``lidar_depth`` column: the occupied LiDAR pixels only.

Public: :func:`encode_sparse`, :func:`encode_sparse_dense`, :func:`decode_sparse`,
:func:`decode_sparse_dense`, :func:`is_sparse_blob`, :func:`sparse_header`, ``SPARSE_CODEC``,
``SPARSE_MAGIC``, ``SPARSE_HEADER_BYTES``.

A projected LiDAR image is ~0.3 % occupied (nuScenes: 3-5k of 1.44 M pixels), so storing it as a
dense PNG-16 spends most of its bytes and all of its encoding time on zeros. ``sparse-u16`` stores
what :class:`~labelgen.geometry.SparseDepth` holds: the row-major flat pixel indices
``row * width + col`` (sorted, each pixel once) and their depths, quantised exactly as the PNG-16
codec quantises (``q = round(d * 256)``, kept where ``q`` lies in ``1..65535``: the same pixels and
the same values ``q / 256`` as ``png16`` of the dense image; a pixel whose depth is not
representable is dropped, as ``png16`` stores 0 there).

Blob layout (little-endian)::

    magic    8 bytes  b"LGspu16\\0"
    width    uint32
    height   uint32
    count    uint32   stored pixels
    comp     uint8    1 = zstd (the only one written)
    pad      3 bytes  0
    payload  zstd of (index deltas as uint32, byte-shuffled) + (q as uint16, byte-shuffled)

Index deltas: the first pixel's index, then the difference to the previous one (>= 1).
Byte-shuffled: all first bytes of the array, then all second bytes, ... (the high bytes of the
deltas are nearly all 0, and zstd finds that at once). The payload holds ``6 * count`` bytes before
compression. On the real nuScenes sample this is ~2.5 bytes per LiDAR pixel, 45 % fewer bytes than
the PNG-16 of the dense image, and encodes in ~0.1-0.3 ms instead of ~7-9 ms (bench/README.md).

Decoding checks the header against the payload (size, sorted in-image indices, non-zero depths), so
a truncated or altered blob is a :class:`~labelgen.manifests.codec.CodecError`, never a wrong image.
"""

from __future__ import annotations

import struct

import numpy as np
import pyarrow as pa

from labelgen.errors import CodecError
from labelgen.geometry import SparseDepth

# The codec's name and its quantum: 1/256 m, the same as the dense PNG-16 codec (labelgen.manifests.codec).
SPARSE_CODEC = "sparse-u16"
DEPTH_SCALE = 256.0

__all__ = [
    "SPARSE_CODEC",
    "SPARSE_MAGIC",
    "SPARSE_HEADER_BYTES",
    "encode_sparse",
    "encode_sparse_dense",
    "decode_sparse",
    "decode_sparse_dense",
    "is_sparse_blob",
    "sparse_header",
]

SPARSE_MAGIC = b"LGspu16\x00"
_HEADER = struct.Struct("<IIIB3x")
SPARSE_HEADER_BYTES = len(SPARSE_MAGIC) + _HEADER.size  # 24
_ZSTD = 1
_ZSTD_LEVEL = 3  # level 1 is no faster on ~25 KB payloads and a little larger
_MAX_SIDE = 1 << 20  # a bound on the header's width / height (the index is int64)


def _codec() -> pa.Codec:
    return pa.Codec("zstd", compression_level=_ZSTD_LEVEL)


def _shuffle(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a.view(np.uint8).reshape(-1, a.itemsize).T).tobytes()


def _unshuffle(buf: memoryview | bytes, n: int, dtype: str) -> np.ndarray:
    item = np.dtype(dtype).itemsize
    planes = np.frombuffer(buf, np.uint8, count=n * item).reshape(item, n)
    return np.ascontiguousarray(planes.T).view(dtype).reshape(n)


def encode_sparse(lidar: SparseDepth) -> bytes:
    """The occupied pixels (sorted flat indices, float32 metres) -> ``sparse-u16`` blob."""
    lin = np.asarray(lidar.lin)
    depth = np.asarray(lidar.depth, dtype=np.float32)
    width, height = int(lidar.width), int(lidar.height)
    if lin.shape != depth.shape or lin.ndim != 1:
        raise CodecError(f"sparse depth: {lin.shape} indices but {depth.shape} depths")
    if not (0 < width <= _MAX_SIDE and 0 < height <= _MAX_SIDE):
        raise CodecError(f"sparse depth: image size {width}x{height} out of range")
    # The same float32 quantisation as codec.quantise_depth256 (so the values equal png16's).
    q = depth * np.float32(DEPTH_SCALE)
    q = np.rint(q, out=q)
    keep = (q >= 1) & (q <= 65535)  # NaN fails both
    if not keep.all():
        lin, q = lin[keep], q[keep]
    n = int(lin.size)
    if n:
        if lin[0] < 0 or lin[-1] >= width * height:
            raise CodecError(f"sparse depth: pixel index outside the {width}x{height} image")
        deltas = np.empty(n, dtype="<u4")
        deltas[0] = lin[0]
        step = np.diff(lin)
        if n > 1 and not step.min() > 0:
            raise CodecError("sparse depth: pixel indices are not strictly increasing")
        deltas[1:] = step
        payload = _codec().compress(_shuffle(deltas) + _shuffle(q.astype("<u2")), asbytes=True)
    else:
        payload = b""
    return SPARSE_MAGIC + _HEADER.pack(width, height, n, _ZSTD) + payload


def encode_sparse_dense(depth_m: np.ndarray) -> bytes:
    """A dense (H, W) depth image (0 / NaN = none) -> ``sparse-u16`` blob (its pixels ``> 0``)."""
    d = np.asarray(depth_m, dtype=np.float32)
    if d.ndim != 2:
        raise CodecError(f"expected an (H, W) depth image, got shape {d.shape}")
    return encode_sparse(SparseDepth.from_dense(np.where(np.isfinite(d), d, 0)))


def is_sparse_blob(blob: bytes | memoryview | None) -> bool:
    """Whether ``blob`` starts with the ``sparse-u16`` magic."""
    return blob is not None and bytes(blob[: len(SPARSE_MAGIC)]) == SPARSE_MAGIC


def sparse_header(blob: bytes | memoryview) -> tuple[int, int, int]:
    """``(width, height, count)`` of a ``sparse-u16`` blob (reads the header only)."""
    if not is_sparse_blob(blob):
        raise CodecError("blob is not sparse-u16 (no LGspu16 magic)")
    if len(blob) < SPARSE_HEADER_BYTES:
        raise CodecError(f"sparse-u16 blob of {len(blob)} bytes is shorter than its header")
    width, height, count, comp = _HEADER.unpack_from(bytes(blob[:SPARSE_HEADER_BYTES]), len(SPARSE_MAGIC))
    if comp != _ZSTD:
        raise CodecError(f"sparse-u16 blob has an unknown compression id {comp}")
    if not (0 < width <= _MAX_SIDE and 0 < height <= _MAX_SIDE) or count > width * height:
        raise CodecError(f"sparse-u16 header is inconsistent ({width}x{height}, {count} pixels)")
    return width, height, count


def decode_sparse(blob: bytes | memoryview) -> SparseDepth:
    """``sparse-u16`` blob -> :class:`~labelgen.geometry.SparseDepth` (sorted int64 flat indices,
    float32 metres ``q / 256``; ``.rows`` / ``.cols`` give the pixel coordinates)."""
    width, height, count = sparse_header(blob)
    if count == 0:
        if len(blob) != SPARSE_HEADER_BYTES:
            raise CodecError("sparse-u16 blob with 0 pixels has a payload")
        return SparseDepth(np.zeros(0, np.int64), np.zeros(0, np.float32), width, height)
    try:
        raw = _codec().decompress(memoryview(blob)[SPARSE_HEADER_BYTES:], decompressed_size=6 * count, asbytes=True)
    except (pa.ArrowException, ValueError, OSError) as exc:
        raise CodecError(f"sparse-u16 payload does not decompress ({str(exc).splitlines()[0]})") from None
    if len(raw) != 6 * count:
        raise CodecError(f"sparse-u16 payload holds {len(raw)} bytes, the header says {6 * count}")
    deltas = _unshuffle(raw, count, "<u4")
    q = _unshuffle(memoryview(raw)[4 * count :], count, "<u2")
    lin = np.cumsum(deltas, dtype=np.int64)
    if (count > 1 and not deltas[1:].min() > 0) or lin[-1] >= width * height or not q.min() > 0:
        raise CodecError("sparse-u16 payload is inconsistent (unsorted or out-of-image pixels, or a 0 depth)")
    return SparseDepth(lin, q.astype(np.float32) / np.float32(DEPTH_SCALE), width, height)


def decode_sparse_dense(blob: bytes | memoryview) -> np.ndarray:
    """``sparse-u16`` blob -> the dense (H, W) float32 image, 0 = none (equal to ``png16``'s decode of
    the same depths)."""
    return decode_sparse(blob).to_dense()
