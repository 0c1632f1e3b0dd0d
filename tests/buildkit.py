"""Small helpers the build-level tests share: the `labelgen build` command line for a synthetic
(nuScenes-layout) world, the bytes of a build folder's tables, and a same-size byte flip."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq


def nuscenes_build_args(root: Path, out: Path, *extra: str, model: str = "sim") -> list[str]:
    """``labelgen build`` arguments for a nuScenes-layout world at ``root`` into ``out`` (quiet)."""
    base = ["build", "--dataset", "nuscenes", "--root", str(root), "--dataset-version", "v1.0-mini", "--model", model]
    return [*base, "--out", str(out), "--quiet", *extra]


def folder_files(out: Path) -> dict[str, bytes]:
    """The bytes of every shard and verdict table, and of the manifest."""
    files = {str(p.relative_to(out)): p.read_bytes() for sub in ("shards", "verdicts") for p in (out / sub).iterdir()}
    files["manifest.json"] = (out / "manifest.json").read_bytes()
    return files


def flip_in_column(path: Path, column: str, where: str = "middle") -> None:
    """Flip one byte inside ``column``'s first column chunk, keeping the file size: in the middle of
    the chunk, or (``where="end"``) three bytes before its end (its last data page)."""
    md = pq.ParquetFile(path).metadata
    col = md.row_group(0).column(md.schema.to_arrow_schema().get_field_index(column))
    start = col.dictionary_page_offset or col.data_page_offset
    offset = start + (col.total_compressed_size // 2 if where == "middle" else col.total_compressed_size - 3)
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    path.write_bytes(bytes(data))
