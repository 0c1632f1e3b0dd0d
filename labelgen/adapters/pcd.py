"""A small, vectorised reader of binary PCD point clouds (the nuPlan / OpenScene ``.pcd`` files).

Public: :func:`read_pcd`, :func:`read_pcd_header`, :func:`parse_pcd_header`, :class:`PcdHeader`,
:class:`PcdError`.

The rules follow nuPlan's reference parser (``nuplan.database.utils.pointclouds.pointcloud``)
and the PCD v0.7 spec:

* The header is ASCII lines ``KEY value...`` up to and including the ``DATA`` line; lines starting
  with ``#`` and blank lines are skipped; keys are case-insensitive.
* ``FIELDS``, ``SIZE``, ``TYPE`` and ``DATA`` are required; ``COUNT`` defaults to all 1;
  ``POINTS`` defaults to ``WIDTH * HEIGHT`` and must equal it when both are given (PCL rejects
  such files too); ``VERSION`` and ``VIEWPOINT`` are parsed and returned but do not change the
  points (PCL's VIEWPOINT is the acquisition pose, it is not applied to the stored points).
* ``TYPE`` I / U / F with ``SIZE`` 1/2/4/8 give signed / unsigned / float numpy dtypes (F needs
  2, 4 or 8). Every ``COUNT`` must be 1 (nuPlan's rule; multi-element fields are refused).
* Only ``DATA binary``: packed little-endian records of ``POINTS`` entries, read in one
  ``np.frombuffer`` with a structured dtype. ``ascii`` and ``binary_compressed`` are refused. A
  body shorter than ``POINTS`` records is an error; trailing bytes are ignored.
* Fields named ``_`` are PCL padding and are dropped. ``x``, ``y`` and ``z`` are returned as
  float32 (as nuPlan does); other fields keep their on-disk dtype.

Every error is a :class:`PcdError` (a :class:`~labelgen.adapters.DatasetError`) naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelgen.adapters import DatasetError

__all__ = ["read_pcd", "read_pcd_header", "parse_pcd_header", "PcdHeader", "PcdError"]

# A header larger than this is not a PCD header (protects against scanning a whole binary file).
_MAX_HEADER_BYTES = 1 << 16
_KNOWN_KEYS = ("version", "fields", "size", "type", "count", "width", "height", "viewpoint", "points", "data")
_KIND = {"I": "i", "U": "u", "F": "f"}


class PcdError(DatasetError):
    """A PCD file is missing, malformed or uses a feature this reader does not support."""


@dataclass(frozen=True)
class PcdHeader:
    """Parsed PCD header; ``data_offset`` is the byte offset of the body in the file."""

    version: str | None
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    viewpoint: tuple[float, ...]
    points: int
    data: str
    data_offset: int

    @property
    def dtype(self) -> np.dtype:
        """Packed little-endian structured dtype of one record (padding fields renamed ``_pad<i>``)."""
        names = [f if f != "_" else f"_pad{i}" for i, f in enumerate(self.fields)]
        formats = [f"<{_KIND[t]}{s}" for t, s in zip(self.types, self.sizes)]
        return np.dtype({"names": names, "formats": formats})  # packed: no alignment


def _ints(path: str, key: str, values: list[str]) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in values)
    except ValueError:
        raise PcdError(f"{path}: PCD header {key.upper()} has non-integer values {' '.join(values)!r}") from None


def parse_pcd_header(head: bytes, path: str = "<pcd>") -> PcdHeader:
    """Parse the header at the start of ``head`` (bytes that contain at least the whole header)."""
    entries: dict[str, list[str]] = {}
    pos = 0
    data_offset = -1
    while pos < len(head):
        end = head.find(b"\n", pos)
        if end < 0:
            break
        raw = head[pos:end]
        pos = end + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PcdError(f"{path}: PCD header line {raw[:40]!r} is not ASCII; the file is not a PCD file") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.lower()
        if key not in _KNOWN_KEYS:
            raise PcdError(
                f"{path}: unknown PCD header key {key.upper()!r} (expected one of {', '.join(k.upper() for k in _KNOWN_KEYS)})"
            )
        if key in entries:
            raise PcdError(f"{path}: PCD header key {key.upper()} appears twice")
        entries[key] = values
        if key == "data":
            data_offset = pos
            break
    if data_offset < 0:
        raise PcdError(
            f"{path}: no 'DATA' line in the first {len(head)} bytes; the file is not a PCD file or is truncated"
        )
    for key in ("fields", "size", "type", "data"):
        if key not in entries:
            raise PcdError(f"{path}: PCD header lacks the required {key.upper()} line")

    fields = tuple(entries["fields"])
    n = len(fields)
    if n == 0:
        raise PcdError(f"{path}: PCD header FIELDS is empty")
    sizes = _ints(path, "size", entries["size"])
    types = tuple(t.upper() for t in entries["type"])
    counts = _ints(path, "count", entries["count"]) if "count" in entries else (1,) * n
    for key, vals in (("size", sizes), ("type", types), ("count", counts)):
        if len(vals) != n:
            raise PcdError(
                f"{path}: PCD header {key.upper()} has {len(vals)} values for {n} FIELDS ({' '.join(fields)})"
            )
    named = [f for f in fields if f != "_"]
    if len(set(named)) != len(named):
        raise PcdError(f"{path}: PCD header FIELDS repeats a field name ({' '.join(fields)})")
    for f, t, s, c in zip(fields, types, sizes, counts):
        if c != 1:
            raise PcdError(
                f"{path}: field {f!r} has COUNT {c}; only COUNT 1 fields are supported (as in nuPlan's reader)"
            )
        if t not in _KIND:
            raise PcdError(f"{path}: field {f!r} has TYPE {t!r}; expected I, U or F")
        if s not in (1, 2, 4, 8) or (t == "F" and s == 1):
            raise PcdError(f"{path}: field {f!r} has TYPE {t} with SIZE {s}; expected SIZE 1/2/4/8 (2/4/8 for F)")

    width = _ints(path, "width", entries.get("width", ["-1"]))
    height = _ints(path, "height", entries.get("height", ["1"]))
    points_v = _ints(path, "points", entries["points"]) if "points" in entries else None
    if len(width) != 1 or len(height) != 1 or (points_v is not None and len(points_v) != 1):
        raise PcdError(f"{path}: PCD header WIDTH/HEIGHT/POINTS must each be one integer")
    w, h = width[0], height[0]
    if points_v is None:
        if w < 0:
            raise PcdError(f"{path}: PCD header has neither POINTS nor WIDTH")
        points = w * h
    else:
        points = points_v[0]
        if w < 0:
            w = points
        if w * h != points:
            raise PcdError(
                f"{path}: PCD header says WIDTH {w} x HEIGHT {h} = {w * h} but POINTS {points}; the header is inconsistent"
            )
    if points < 0:
        raise PcdError(f"{path}: PCD header POINTS is negative ({points})")

    viewpoint = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    if "viewpoint" in entries:
        try:
            viewpoint = tuple(float(v) for v in entries["viewpoint"])
        except ValueError:
            raise PcdError(f"{path}: PCD header VIEWPOINT is not numeric") from None
        if len(viewpoint) != 7:
            raise PcdError(
                f"{path}: PCD header VIEWPOINT has {len(viewpoint)} values; expected 7 (tx ty tz qw qx qy qz)"
            )
    data = entries["data"][0].lower() if entries["data"] else ""
    version = entries["version"][0] if entries.get("version") else None
    return PcdHeader(version, fields, sizes, types, counts, w, h, viewpoint, points, data, data_offset)


def read_pcd_header(path: str | Path) -> PcdHeader:
    """Header of the PCD file at ``path`` (reads at most 64 KiB)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            head = fh.read(_MAX_HEADER_BYTES)
    except OSError as exc:
        raise PcdError(f"{path}: cannot read point cloud ({exc.strerror or exc})") from exc
    return parse_pcd_header(head, str(path))


def read_pcd(path: str | Path) -> dict[str, np.ndarray]:
    """Fields of a binary PCD file as 1-D arrays of ``POINTS`` entries.

    ``x``, ``y``, ``z`` are float32; other fields keep the header's dtype; padding (``_``) fields are
    dropped. Raises :class:`PcdError` naming the file for anything malformed or unsupported.
    """
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise PcdError(f"{path}: cannot read point cloud ({exc.strerror or exc})") from exc
    header = parse_pcd_header(blob[:_MAX_HEADER_BYTES], str(path))
    if header.data != "binary":
        raise PcdError(
            f"{path}: PCD 'DATA {header.data}' is not supported; only 'DATA binary' (as written by nuPlan/OpenScene). "
            "Convert the file, e.g. with pcl_convert_pcd_ascii_binary <in> <out> 1"
        )
    dtype = header.dtype
    need = header.points * dtype.itemsize
    have = len(blob) - header.data_offset
    if have < need:
        raise PcdError(
            f"{path}: body holds {have} bytes but POINTS {header.points} x {dtype.itemsize}-byte records need {need}; "
            "the file is truncated or its POINTS count is wrong. Re-download it."
        )
    records = np.frombuffer(blob, dtype=dtype, count=header.points, offset=header.data_offset)
    out: dict[str, np.ndarray] = {}
    for name in header.fields:
        if name == "_":
            continue
        col = records[name]
        # Copy out of the packed record buffer: gives aligned, writeable, native-order arrays.
        out[name] = col.astype(np.float32) if name in ("x", "y", "z") else col.astype(col.dtype.newbyteorder("="))
    return out
