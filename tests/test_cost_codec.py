"""The fast PNG-16 writer (labelgen's own Paeth rows + libdeflate) and the ``jpegxl-log`` codec."""

from __future__ import annotations

import io
import math
import struct
import sys

import cv2
import numpy as np
import pytest

from labelgen import _kernels
from labelgen.manifests import codec as C

needs_ic = pytest.mark.skipif(not C.codec_available("jpegxl-log"), reason="needs imagecodecs (labelgen[codecs])")


def depth_maps() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    h, w = 90, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    smooth = (2.0 + 40.0 * yy / h + 3.0 * np.sin(xx / 9.0)).astype(np.float32)
    noisy = (smooth * (1 + 0.01 * rng.standard_normal((h, w)))).astype(np.float32)
    edges = rng.uniform(0.5, 250.0, size=(37, 53)).astype(np.float32)
    edges[::5, ::7] = 0
    edges[0, :8] = [np.nan, -1.0, 300.0, np.inf, 1e-4, 0.0015, 0.002, 255.99]
    holes = noisy.copy()
    holes[10:40, 20:90] = 0
    return [smooth, noisy, edges, holes, np.zeros((4, 6), np.float32), np.full((1, 1), 7.5, np.float32)]


def cv2_png16(d: np.ndarray) -> bytes:
    return cv2.imencode(".png", C.quantise_depth256(d))[1].tobytes()


@needs_ic
@pytest.mark.parametrize("i", range(6))
def test_fast_png_writer_stores_the_same_pixels_as_opencv(i, monkeypatch):
    d = depth_maps()[i]
    blob = C.encode_depth(d, "png16")
    assert blob.startswith(b"\x89PNG") and C.sniff_codec(blob) == "png16"
    q = C.quantise_depth256(d)
    # every reader gets the uint16 image OpenCV would have written
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED).reshape(q.shape), q)
    np.testing.assert_array_equal(C.decode_depth(blob), C.decode_depth(cv2_png16(d)))
    from PIL import Image

    np.testing.assert_array_equal(np.array(Image.open(io.BytesIO(blob))).reshape(q.shape), q)
    # the fused quantise + filter pass is the filter of the quantised image
    np.testing.assert_array_equal(_kernels.png16_paeth_depth(d, C.DEPTH_SCALE), _kernels.png16_paeth_rows(q))
    # the writer is really labelgen's: OpenCV's (PNG_WRITER = "opencv") gives other bytes, same pixels
    monkeypatch.setattr(C, "PNG_WRITER", "opencv")
    slow = C.encode_depth(d, "png16")
    np.testing.assert_array_equal(C.decode_depth(slow), C.decode_depth(blob))


def test_png16_without_imagecodecs_falls_back_to_opencv(monkeypatch):
    monkeypatch.setitem(sys.modules, "imagecodecs", None)
    monkeypatch.setattr(C, "_DEFLATE", None)
    d = depth_maps()[1]
    blob = C.encode_depth(d, "png16")
    assert blob == C._png_encode(C.quantise_depth256(d), False)
    np.testing.assert_array_equal(C.decode_depth(blob), C.quantise_depth256(d) / np.float32(256))
    monkeypatch.setattr(C, "_DEFLATE", None)  # found again afterwards


def test_paeth_rows_are_the_png_filter():
    """The filter against the PNG spec's definition, byte by byte, on random 16-bit values."""
    q = np.random.default_rng(1).integers(0, 65536, (5, 7)).astype(np.uint16)
    rows = _kernels.png16_paeth_rows(q)
    raw = np.zeros((q.shape[0], 2 * q.shape[1]), np.int32)
    raw[:, 0::2], raw[:, 1::2] = q >> 8, q & 255

    def paeth(a, b, c):
        p = a + b - c
        pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
        return a if pa <= pb and pa <= pc else (b if pb <= pc else c)

    for y in range(q.shape[0]):
        assert rows[y, 0] == 4
        for i in range(raw.shape[1]):
            a = raw[y, i - 2] if i >= 2 else 0
            b = raw[y - 1, i] if y else 0
            c = raw[y - 1, i - 2] if y and i >= 2 else 0
            assert rows[y, 1 + i] == (raw[y, i] - paeth(a, b, c)) % 256


@needs_ic
def test_jpegxl_log_layout_and_bound():
    d = depth_maps()[1]
    blob = C.encode_depth(d, "jpegxl-log")
    assert blob[:8] == C.LOGJXL_MAGIC and C.sniff_codec(blob) == "jpegxl-log"
    near, step = struct.unpack_from("<dd", blob, 8)
    keep = C.quantise_depth256(d) > 0
    assert near == float(d[keep].min()) and step == C.LOG_STEP
    assert math.expm1(step / 2) < C.LOG_REL_ERROR  # the rounding bound, with room for float32
    back = C.decode_depth(blob, "jpegxl-log")
    np.testing.assert_array_equal(back > 0, keep)
    rel = np.abs(back[keep].astype(np.float64) - d[keep]) / d[keep]
    assert rel.max() <= C.LOG_REL_ERROR and rel.max() > 0.5 * C.LOG_REL_ERROR  # the bound, and not far below it
    assert C.max_error("jpegxl-log") == (math.inf, C.LOG_REL_ERROR)
    # decoding by the descriptive id, and a re-encode of the decoded label is the same label
    np.testing.assert_array_equal(C.decode_depth(blob, C.CODEC_IDS["jpegxl-log"]), back)
    np.testing.assert_array_equal(C.decode_depth(C.encode_depth(back, "jpegxl-log")), back)
    # the payload is ln(d / near) / step + 1 as uint16 (0 = none), what the header says
    import imagecodecs

    q = imagecodecs.jpegxl_decode(blob[24:])
    np.testing.assert_array_equal(q[keep], np.rint(np.log(d[keep] / np.float64(near)) / step) + 1)
    assert not q[~keep].any()
    with pytest.raises(C.CodecError, match="invalid near/step"):
        C.decode_depth(C.LOGJXL_MAGIC + struct.pack("<dd", -1.0, step) + blob[24:])
    with pytest.raises(C.CodecError, match="shorter than its header"):
        C.decode_depth(C.LOGJXL_MAGIC + b"\x00" * 4)
