"""A build folder read where people read datasets, with no labelgen code: Hugging Face
``datasets.load_dataset(OUT)`` (through the dataset card OUT/README.md), pyarrow.dataset, pandas,
polars and DuckDB, each joining labels and verdicts on (scene, frame_index, camera).

Run on a copy of the shared demo build after ``labelgen audit`` (whose pictures in OUT/audit/ must
not be taken for data). ``datasets`` runs in a subprocess with its caches in a temporary folder and
offline (``HF_HOME``, ``HF_DATASETS_CACHE``, ``HF_DATASETS_OFFLINE``, ``HF_HUB_OFFLINE``). Each
reader is skipped when its package is not installed (``pip install 'labelgen[test]'`` has them).
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pytest
from click.testing import CliRunner
from conftest import copy_build

from labelgen.manifests.schema import KEY, LABEL_FIELDS, VERDICT_COLUMNS
from labelgen.reader import LabelSet

VERDICT_NAMES = [c.name for c in VERDICT_COLUMNS]


@pytest.fixture(scope="module")
def audited(injected_demo_build, tmp_path_factory) -> Path:
    """A copy of the demo build with an audit report in OUT/audit/."""
    from labelgen.audit.cli import audit

    out = copy_build(injected_demo_build, tmp_path_factory.mktemp("generic") / "labels")
    result = CliRunner().invoke(audit, [str(out), "--quiet", "--examples", "1"])
    assert result.exit_code == 0, result.output
    pictures = [p for p in (out / "audit").rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".webp")]
    assert pictures, "the audit wrote no pictures: this test would not show that they are left out"
    return out


@pytest.fixture(scope="module")
def truth(audited) -> dict:
    """What the build holds, read with labelgen: keys in order, accepted keys, one depth image."""
    labels = LabelSet(audited)
    rows = list(labels.rows())
    first = rows[0]
    return {
        "keys": sorted((r["scene"], r["frame_index"], r["camera"]) for r in rows),
        "accepted": sorted((r["scene"], r["frame_index"], r["camera"]) for r in rows if r["accepted"]),
        "first_key": (first["scene"], first["frame_index"], first["camera"]),
        "first_depth": labels.decode_depth(first),
        "manifest": json.loads((audited / "manifest.json").read_text()),
    }


_LOAD = r"""
import json, sys
import datasets
out = sys.argv[1]
labels = datasets.load_dataset(out)
verdicts = datasets.load_dataset(out, "verdicts")
lab, ver = labels["train"], verdicts["train"]
print(json.dumps({
    "splits": sorted(labels), "verdict_splits": sorted(verdicts),
    "columns": lab.column_names, "verdict_columns": ver.column_names,
    "keys": sorted([r["scene"], r["frame_index"], r["camera"]] for r in lab.select_columns(["scene", "frame_index", "camera"])),
    "accepted": sorted([r["scene"], r["frame_index"], r["camera"]] for r in ver if r["accepted"]),
    "first": {k: lab[0][k] for k in ("scene", "frame_index", "camera")},
    "depth_hex": lab[0]["depth"].hex(),
    "cache_files": [f["filename"] for f in lab.cache_files],
}))
"""


def test_datasets_load_dataset_gives_the_label_rows_and_the_verdicts_config(audited, truth, tmp_path) -> None:
    pytest.importorskip("datasets")
    cache = tmp_path / "hf"
    env = {
        **os.environ,
        "HF_HOME": str(cache),
        "HF_DATASETS_CACHE": str(cache / "datasets"),
        "HF_DATASETS_OFFLINE": "1",
        "HF_HUB_OFFLINE": "1",
    }
    proc = subprocess.run(
        [sys.executable, "-c", _LOAD, str(audited)], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["splits"] == ["train"] and got["verdict_splits"] == ["train"]
    assert got["columns"] == list(LABEL_FIELDS)  # the label rows, not the audit's pictures
    assert got["verdict_columns"] == VERDICT_NAMES
    assert [tuple(k) for k in got["keys"]] == truth["keys"]
    assert [tuple(k) for k in got["accepted"]] == truth["accepted"]
    assert len(got["keys"]) == truth["manifest"]["totals"]["images"]
    assert len(got["accepted"]) == truth["manifest"]["totals"]["accepted"]
    assert all(str(cache) in f for f in got["cache_files"])  # the cache stayed in the temporary folder
    # The first row's depth blob decodes as the card says (PNG-16 / 256) to labelgen's depth.
    cv2 = pytest.importorskip("cv2")
    blob = bytes.fromhex(got["depth_hex"])
    key = (got["first"]["scene"], got["first"]["frame_index"], got["first"]["camera"])
    labels = LabelSet(audited)
    (row,) = [r for r in labels.rows(scene=key[0]) if (r["frame_index"], r["camera"]) == key[1:]]
    decoded = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED) / 256.0
    np.testing.assert_array_equal(decoded.astype(np.float32), labels.decode_depth(row))


def test_the_cards_pillow_snippet_decodes_the_same_depth(audited, truth) -> None:
    image = pytest.importorskip("PIL.Image")
    table = ds.dataset(audited / "shards").to_table(columns=[*KEY, "depth"])
    first = next(r for r in table.to_pylist() if (r["scene"], r["frame_index"], r["camera"]) == truth["first_key"])
    depth = np.asarray(image.open(io.BytesIO(first["depth"])), dtype=np.float64) / 256.0
    np.testing.assert_array_equal(depth.astype(np.float32), truth["first_depth"])


def test_pyarrow_dataset_reads_both_folders_and_joins_on_the_key(audited, truth) -> None:
    labels = ds.dataset(audited / "shards").to_table()
    verdicts = ds.dataset(audited / "verdicts").to_table()
    assert labels.column_names == list(LABEL_FIELDS) and verdicts.column_names == VERDICT_NAMES
    # docs/schema.md: join the keys (Acero carries no list columns), then take.
    pairs = (
        labels.select(list(KEY))
        .append_column("_l", pa.array(np.arange(labels.num_rows)))
        .join(verdicts.select(list(KEY)).append_column("_v", pa.array(np.arange(verdicts.num_rows))), keys=list(KEY))
    )
    joined = labels.take(pairs["_l"]).append_column("accepted", verdicts["accepted"].take(pairs["_v"]))
    assert joined.num_rows == labels.num_rows == len(truth["keys"])
    keys = sorted(zip(*(joined[k].to_pylist() for k in KEY), strict=True))
    assert keys == truth["keys"]
    accepted = [
        k
        for k, a in zip(
            zip(*(joined[k].to_pylist() for k in KEY), strict=True), joined["accepted"].to_pylist(), strict=True
        )
        if a
    ]
    assert sorted(accepted) == truth["accepted"]


def test_pandas_reads_and_joins(audited, truth) -> None:
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(audited / "shards").merge(pd.read_parquet(audited / "verdicts"), on=list(KEY))
    assert len(df) == len(truth["keys"]) and set(LABEL_FIELDS) | set(VERDICT_NAMES) == set(df.columns)
    assert sorted(map(tuple, df[list(KEY)].itertuples(index=False))) == truth["keys"]
    accepted = df[df.accepted]
    assert sorted(map(tuple, accepted[list(KEY)].itertuples(index=False))) == truth["accepted"]


def test_polars_reads_and_joins(audited, truth) -> None:
    pl = pytest.importorskip("polars")
    df = pl.read_parquet(str(audited / "shards" / "*.parquet")).join(
        pl.read_parquet(str(audited / "verdicts" / "*.parquet")), on=list(KEY)
    )
    assert df.height == len(truth["keys"])
    assert sorted(df.select(list(KEY)).iter_rows()) == truth["keys"]
    assert sorted(df.filter(pl.col("accepted")).select(list(KEY)).iter_rows()) == truth["accepted"]


def test_duckdb_reads_and_joins(audited, truth) -> None:
    duckdb = pytest.importorskip("duckdb")
    con = duckdb.connect()
    shards, verdicts = (str(audited / sub / "*.parquet") for sub in ("shards", "verdicts"))
    key = ", ".join(KEY)
    rows = con.execute(
        f"SELECT {key}, accepted FROM '{shards}' JOIN '{verdicts}' USING ({key}) ORDER BY {key}"
    ).fetchall()
    assert [r[:3] for r in rows] == truth["keys"]
    assert [r[:3] for r in rows if r[3]] == truth["accepted"]
    (n,) = con.execute(f"SELECT count(*) FROM '{shards}'").fetchone()
    assert n == truth["manifest"]["totals"]["images"]
