"""Small helpers the build-level tests share: a tiny synthetic (nuScenes-layout) world, the
`labelgen build` command line for it and a build of it, the bytes of a build folder's tables, and
a same-size byte flip."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq


def nuscenes_build_args(root: Path, out: Path, *extra: str, model: str = "sim") -> list[str]:
    """``labelgen build`` arguments for a nuScenes-layout world at ``root`` into ``out`` (quiet)."""
    base = ["build", "--dataset", "nuscenes", "--root", str(root), "--dataset-version", "v1.0-mini", "--model", model]
    return [*base, "--out", str(out), "--quiet", *extra]


def tiny_world(factory, name: str, scenes: int, seed: int, samples: int = 1, inject: bool = False) -> Path:
    """A 160x96 synthetic world in a new folder of pytest's ``tmp_path_factory``."""
    from labelgen.synthetic import generate_world

    root = factory.mktemp(name)
    return Path(
        generate_world(root, scenes=scenes, samples=samples, seed=seed, width=160, height=96, inject=inject).root
    )


def cli_build(root: Path, out: Path, *extra: str) -> Path:
    """``labelgen build`` of the world at ``root`` into ``out`` in this process; asserts it succeeded."""
    from click.testing import CliRunner

    from labelgen.cli import cli

    result = CliRunner().invoke(cli, nuscenes_build_args(root, out, *extra))
    assert result.exit_code == 0, result.output
    return out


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
