"""``labelgen verify OUT``: prove a build folder is intact, consistent and readable.

Public: :func:`verify_build`, :class:`VerifyReport`, :class:`Problem`.

A build (schema version 2) is a label shard ``OUT/shards/<name>.parquet``, a verdict table
``OUT/verdicts/<name>.parquet`` and a record ``OUT/records/<name>.json`` per scene, and
``OUT/manifest.json`` written from the records. Checks:

* the manifest is JSON of this schema version (an older folder is one problem naming
  ``labelgen upgrade OUT``), its ``label_sha256`` is its shards' label hash and its ``thresholds``
  are those its verdict tables were judged with (their metadata) under its ``verdict_sha256``;
* every shard and verdict table the manifest names lies in ``OUT/shards`` / ``OUT/verdicts`` at the
  scene's file name, exists with the listed size and sha256 (every file is re-hashed: one flipped
  byte anywhere is found), and its manifest entry equals its scene's record (path, size, sha256,
  rows, hashes);
* each file opens as Parquet, carries labelgen metadata of this schema version, the right kind and
  scene, the recorded row count, and exactly the Arrow schema of :func:`shard_schema` /
  :func:`verdict_schema`;
* every data page of every column reads (a corrupt page under an intact footer is a problem
  naming the file, never a traceback); every ``depth`` and ``lidar_depth`` blob decodes as PNG-16
  at the row's width x height, every embedded ``image`` decodes, and every row's geometry is
  finite (``labelgen.reader.geometry_finite``: readers give a row without it no points);
* a verdict table holds exactly the keys ``(scene, frame_index, camera)`` of its shard, once each;
  its counts (accepted, rejected, errors, per pattern and rule) and thresholds equal its record's,
  and its manifest entry equals the record; it was judged for the shard's label hash and with the manifest's
  verdict hash (otherwise: "stale verdicts");
* no scene is in two shards or two verdict tables, every shard has a verdict table;
* the manifest's ``totals``, ``patterns`` and ``rules`` equal the sums over the verdict tables, and
  its scenes and failed scenes are those of ``OUT/records``;
* Parquet files in ``OUT/shards`` or ``OUT/verdicts`` that the manifest does not name are problems
  (a foreign Parquet file is named as such); temporaries of a killed build are warnings (the next
  build removes them).

Every problem is collected (not just the first), each naming the file. Blobs are decoded one
record batch at a time, so memory stays bounded by a batch whatever the shard size.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from labelgen import storage
from labelgen.errors import StorageError
from labelgen.manifests.codec import CodecError, decode_depth
from labelgen.manifests.manifest import MANIFEST_NAME
from labelgen.manifests.schema import KEY, VERDICT_FIELDS, shard_schema, verdict_schema
from labelgen.manifests.shards import META_KEY, file_sha256, shard_name
from labelgen.manifests.store import RECORDS_DIR, FolderSchemaError, check_schema, verdict_summary
from labelgen.reader import geometry_finite
from labelgen.text import plural

__all__ = ["verify_build", "VerifyReport", "Problem"]

_DEPTH_BLOBS = ("depth", "lidar_depth")
# At most this many bad blobs (or keys) are listed per file and column; the rest are counted.
_MAX_LISTED = 5
_COUNTS = ("accepted", "rejected", "errors")
_GEOMETRY = ("K", "K_label", "distortion", "T_ego_cam", "T_world_ego", "frame_T_world_ego")


@dataclass
class Problem:
    """One thing wrong with the build: the file (relative to OUT) and what is wrong with it."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


@dataclass
class VerifyReport:
    out: Path | str
    problems: list[Problem] = field(default_factory=list)
    warnings: list[Problem] = field(default_factory=list)
    shards: int = 0
    verdict_tables: int = 0
    rows: int = 0
    blobs: int = 0
    images: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        """Human-readable result: one line per problem and warning, then a summary line."""
        out = [f"PROBLEM {p}" for p in self.problems] + [f"warning {w}" for w in self.warnings]
        status = "OK" if self.ok else f"FAILED ({plural(len(self.problems), 'problem')})"
        images = f", {self.images} embedded images decoded" if self.images else ""
        out.append(
            f"verify {self.out}: {status}: {plural(self.shards, 'shard')}, {plural(self.verdict_tables, 'verdict table')}, "
            f"{plural(self.rows, 'row')}, {plural(self.blobs, 'depth blob')} decoded{images}"
        )
        return out

    def problem(self, path: str, message: str) -> None:
        self.problems.append(Problem(path, message))


@dataclass
class _Scene:
    """What verify learnt about one scene of the manifest."""

    scene: str
    shard_rel: str
    record: dict[str, Any] | None = None
    label_sha256: str | None = None
    keys: list[tuple[Any, ...]] | None = None  # the shard's keys, in file order (None: unreadable)
    errors: list[bool] | None = None
    counts: dict[str, Any] | None = None  # from the verdict table (None: not computed)
    verdict_sha256: str | None = None  # from the verdict table's metadata
    thresholds: Any = None  # from the verdict table's metadata


def verify_build(out: Path | str, progress: bool = False) -> VerifyReport:
    """Check the build folder ``out`` against its manifest and records; never raises for a broken build."""
    from tqdm import tqdm

    out = storage.location(out)
    report = VerifyReport(out=out)
    manifest = _load_manifest(out, report)
    if manifest is None:
        return report
    shard_entries = manifest.get("shards")
    verdict_entries = manifest.get("verdicts")
    if not isinstance(shard_entries, list):
        report.problem(MANIFEST_NAME, "has no 'shards' list; rebuild it with `labelgen build`")
        return report
    if not isinstance(verdict_entries, list):
        report.problem(MANIFEST_NAME, "has no 'verdicts' list; rebuild it with `labelgen build`")
        verdict_entries = []
    fix = f"re-judge with `labelgen build --out {out} --refilter`"

    named: set[Path | str] = set()
    scenes: dict[str, _Scene] = {}
    for entry in tqdm(shard_entries, desc="verify", unit="shard", disable=not progress, dynamic_ncols=True):
        scene = _check_entry(out, entry, "shards", named, report)
        if scene is None:
            continue
        rel = entry["path"]
        if scene in scenes:
            report.problem(rel, f"scene {scene!r} is also in {scenes[scene].shard_rel}: a scene in two shards")
            continue
        info = scenes[scene] = _Scene(scene=scene, shard_rel=rel)
        info.record = _record(out, scene, report)
        report.shards += 1
        _verify_shard(out, info, entry, report)

    manifest_vsha = manifest.get("verdict_sha256")
    with_verdicts: dict[str, str] = {}
    for entry in verdict_entries:
        scene = _check_entry(out, entry, "verdicts", named, report)
        if scene is None:
            continue
        rel = entry["path"]
        if scene in with_verdicts:
            report.problem(rel, f"scene {scene!r} also has {with_verdicts[scene]}: a scene with two verdict tables")
            continue
        with_verdicts[scene] = rel
        info = scenes.get(scene)
        if info is None:
            report.problem(rel, f"verdict table of scene {scene!r}, which has no shard in the manifest")
            continue
        report.verdict_tables += 1
        _verify_verdicts(out, info, entry, manifest_vsha, fix, report)
    for scene, info in scenes.items():
        if scene not in with_verdicts:
            report.problem(info.shard_rel, f"scene {scene!r} has no verdict table in the manifest; {fix}")

    _verify_totals(manifest, scenes, report)
    _verify_hashes(out, manifest, scenes, report)
    _verify_records(out, manifest, scenes, report)
    for folder in ("shards", "verdicts"):
        _unknown_files(out, folder, named, scenes, report)
    for folder in ("shards", "verdicts", RECORDS_DIR):
        # (an object store holds no temporaries: files are uploaded complete)
        if isinstance(out, Path) and (out / folder).is_dir():
            for tmp in sorted((out / folder).glob(".*.tmp-*")):
                report.warnings.append(
                    Problem(_rel(out, tmp), "temporary of an interrupted build (the next build removes it)")
                )
    return report


# --- the manifest and its entries ---------------------------------------------------------------


def _load_manifest(out: Path | str, report: VerifyReport) -> dict[str, Any] | None:
    try:
        manifest = json.loads(storage.read_bytes(storage.join(out, MANIFEST_NAME)))
    except FileNotFoundError:
        reason = storage.missing_reason(out)
        report.problem(
            MANIFEST_NAME,
            f"missing: {reason}"
            if reason
            else "missing; is this a labelgen build folder? (`labelgen build` writes it)",
        )
        return None
    except StorageError:  # the store could not be reached or refused: one line on the command line
        raise
    except (OSError, ValueError) as exc:
        report.problem(MANIFEST_NAME, f"unreadable JSON ({exc}); rebuild it with `labelgen build`")
        return None
    if not isinstance(manifest, dict):
        report.problem(MANIFEST_NAME, "not a JSON object; rebuild it with `labelgen build`")
        return None
    try:
        check_schema(manifest, storage.join(out, MANIFEST_NAME), out=out)
    except FolderSchemaError as exc:
        report.problem(MANIFEST_NAME, _strip_path(str(exc), storage.join(out, MANIFEST_NAME)))
        return None
    return manifest


def _check_entry(out: Path | str, entry: Any, folder: str, named: set[Path | str], report: VerifyReport) -> str | None:
    """The scene of a manifest entry whose path is a new file of ``OUT/<folder>`` at the scene's
    name; None (with a problem) otherwise."""
    rel = str(entry.get("path", "")) if isinstance(entry, dict) else ""
    if not rel:
        report.problem(MANIFEST_NAME, f"{folder} entry without a path: {entry!r}")
        return None
    if Path(rel).is_absolute() or ".." in Path(rel).parts:
        report.problem(
            rel, f"manifest path is absolute or has '..' (entries name files in OUT/{folder}); refusing to read it"
        )
        return None
    if isinstance(out, Path):
        path: Path | str = (out / rel).resolve()
        inside = path.parent == (out / folder).resolve()
    else:  # a key: exactly <folder>/<name>
        path = storage.join(out, rel)
        inside = rel.startswith(f"{folder}/") and "/" not in rel[len(folder) + 1 :] and rel != f"{folder}/"
    if not inside:
        # A manifest must not make verify (or a trainer) read files outside OUT/shards, OUT/verdicts.
        report.problem(rel, f"manifest path is not a file in OUT/{folder}; refusing to read it")
        return None
    if path in named:
        report.problem(rel, "named twice in the manifest")
        return None
    named.add(path)
    scene = entry.get("scene") if folder == "verdicts" else _one_scene(entry.get("scenes"))
    if not isinstance(scene, str):
        report.problem(rel, f"manifest entry names no scene ({entry!r}); rebuild the manifest with `labelgen build`")
        return None
    expected = f"{folder}/{shard_name(scene)}.parquet"
    if rel != expected:
        report.problem(rel, f"scene {scene!r} belongs in {expected}; rebuild the manifest with `labelgen build`")
    return scene


def _one_scene(scenes: Any) -> str | None:
    return scenes[0] if isinstance(scenes, list) and len(scenes) == 1 and isinstance(scenes[0], str) else None


def _record(out: Path | str, scene: str, report: VerifyReport) -> dict[str, Any] | None:
    rel = f"{RECORDS_DIR}/{shard_name(scene)}.json"
    try:
        rec = json.loads(storage.read_bytes(storage.join(out, rel)))
    except FileNotFoundError:
        report.problem(rel, f"missing: the manifest lists scene {scene!r} but it has no record (re-run the build)")
        return None
    except (OSError, ValueError) as exc:
        report.problem(rel, f"unreadable JSON ({exc}); delete it and re-run the build to redo the scene")
        return None
    if not isinstance(rec, dict) or rec.get("scene") != scene:
        report.problem(rel, f"not the record of scene {scene!r}; delete it and re-run the build")
        return None
    if rec.get("status") != "built":
        report.problem(rel, f"scene {scene!r} is recorded as {rec.get('status')!r} but the manifest lists its shard")
        return None
    return rec


def _compare_record(
    rel: str, entry: dict[str, Any], recorded: dict[str, Any], keys: Iterable[str], report: VerifyReport
) -> None:
    """The manifest entry of a file equals what its record says (the manifest is built from records)."""
    for key in keys:
        if key in entry and entry.get(key) != recorded.get(key):
            report.problem(
                rel,
                f"manifest {key} {_short(entry.get(key))} differs from its record's {_short(recorded.get(key))} "
                "(stale manifest: rewrite it with `labelgen build`)",
            )


def _check_file(out: Path | str, rel: str, entry: dict[str, Any], report: VerifyReport) -> bool:
    """Size and sha256 of a listed file; False when it is missing."""
    path = storage.join(out, rel)
    st = storage.stat(path)
    if st is None:
        report.problem(rel, "missing: named in the manifest but not on disk (re-run the build to resume it)")
        return False
    size = st.size
    if "bytes" in entry and size != entry["bytes"]:
        report.problem(rel, f"size is {size} bytes, the manifest recorded {entry['bytes']} (truncated?)")
    if "sha256" in entry:
        digest = file_sha256(path)
        if digest != entry["sha256"]:
            report.problem(
                rel, f"sha256 mismatch: file {digest[:16]}..., manifest {str(entry['sha256'])[:16]}... (corrupt)"
            )
    return True


def _parquet(path: Path | str) -> pq.ParquetFile:
    """A Parquet file, local or an object (read with ranged GETs; the handle closes with the object)."""
    return pq.ParquetFile(path if isinstance(path, Path) else storage.open_input(path))


def _open(out: Path | str, rel: str, kind: str, scene: str, report: VerifyReport) -> pq.ParquetFile | None:
    """Open a listed Parquet file and check its labelgen metadata (version, kind, scene)."""
    path = storage.join(out, rel)
    try:
        pf = _parquet(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a verification finding
        report.problem(rel, f"does not open as Parquet ({_why(exc)})")
        return None
    meta = _meta(pf)
    if meta is None:
        report.problem(rel, "no 'labelgen' JSON in the Parquet metadata: not a labelgen file")
        return pf
    try:
        check_schema(meta, path)
    except FolderSchemaError as exc:
        report.problem(rel, _strip_path(str(exc), path))
    if meta.get("kind") != kind:
        report.problem(rel, f"metadata kind is {meta.get('kind')!r}, expected {kind!r}")
    if meta.get("scene") != scene:
        report.problem(rel, f"metadata names scene {meta.get('scene')!r}, the manifest {scene!r}")
    return pf


def _meta(pf: pq.ParquetFile) -> dict[str, Any] | None:
    raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
    if raw is None:
        return None
    try:
        meta = json.loads(raw)
    except ValueError:
        return None
    return meta if isinstance(meta, dict) else None


def _schema_problems(rel: str, actual: pa.Schema, expected: pa.Schema, report: VerifyReport) -> None:
    """The file's Arrow schema must equal ``expected`` (names, order, types)."""
    have = {f.name: f.type for f in actual}
    want = {f.name: f.type for f in expected}
    for name, typ in want.items():
        if name not in have:
            report.problem(rel, f"column {name!r} is missing")
        elif not have[name].equals(typ):
            report.problem(rel, f"column {name!r} has type {have[name]}, expected {typ}")
    inside = [n for n in have if n not in want and n in VERDICT_FIELDS]
    if inside:
        report.problem(
            rel,
            f"has the verdict column(s) {', '.join(inside)}, which belong in OUT/verdicts (a shard of schema version 1?)",
        )
    for name in have:
        if name not in want and name not in inside:
            report.problem(rel, f"column {name!r} is not in the schema")
    if [n for n in actual.names if n in want] != [n for n in expected.names if n in have]:
        report.problem(rel, f"columns are in another order than the schema's ({', '.join(expected.names)})")


# --- shards -------------------------------------------------------------------------------------


def _verify_shard(out: Path | str, info: _Scene, entry: dict[str, Any], report: VerifyReport) -> None:
    rel = info.shard_rel
    rec = info.record
    if rec is not None:
        recorded = {**(rec.get("shard") or {}), "label_sha256": rec.get("label_sha256")}
        _compare_record(rel, entry, recorded, ("path", "rows", "bytes", "sha256", "label_sha256"), report)
    info.label_sha256 = entry.get("label_sha256")
    if not _check_file(out, rel, entry, report):
        return
    pf = _open(out, rel, "labels", info.scene, report)
    if pf is None:
        return
    meta = _meta(pf) or {}
    if "label_sha256" in entry and meta.get("label_sha256") != entry["label_sha256"]:
        report.problem(
            rel,
            f"label_sha256 {_short(meta.get('label_sha256'))} differs from the manifest's "
            f"{_short(entry['label_sha256'])} (rebuild the scene)",
        )
    info.label_sha256 = meta.get("label_sha256", info.label_sha256)
    rows = pf.metadata.num_rows
    if "rows" in entry and rows != entry["rows"]:
        report.problem(rel, f"has {rows} rows, the manifest recorded {entry['rows']}")
    report.rows += rows
    _schema_problems(rel, pf.schema_arrow, shard_schema(), report)
    names = pf.schema_arrow.names
    if not all(k in names for k in (*KEY, "error")):
        return
    try:
        # Every column is read (every data page decompressed and decoded), not only the blobs.
        keys, errors = _verify_blobs(rel, pf.iter_batches(batch_size=64), report)
    except Exception as exc:  # noqa: BLE001 - a page that fails to decompress or parse is a finding
        report.problem(rel, f"data pages do not read ({_why(exc)}); rebuild the scene")
        return
    others = sorted({k[0] for k in keys if k[0] != info.scene}, key=str)
    if others:
        report.problem(rel, f"holds rows of other scenes ({', '.join(map(repr, others[:5]))}): a scene in two files")
    dups = [k for k, n in Counter(keys).items() if n > 1]
    if dups:
        report.problem(rel, f"{len(dups)} keys appear twice, e.g. {_key(dups[0])}")
    info.keys, info.errors = keys, errors


def _verify_blobs(
    rel: str, batches: Iterable[pa.RecordBatch], report: VerifyReport
) -> tuple[list[tuple[Any, ...]], list[bool]]:
    """Decode every blob and check every row's geometry; returns the keys and error flags of the
    shard's rows, in file order."""
    bad = dict.fromkeys((*_DEPTH_BLOBS, "image"), 0)
    keys: list[tuple[Any, ...]] = []
    errors: list[bool] = []
    non_finite: list[str] = []
    row0 = 0
    for batch in batches:
        wanted = (*_DEPTH_BLOBS, "image", "width", "height", "label_width", "label_height", *KEY, "error", *_GEOMETRY)
        cols = {name: batch.column(name).to_pylist() for name in batch.schema.names if name in wanted}
        n = batch.num_rows
        keys.extend(zip(*(cols[k] for k in KEY)))
        errors.extend(e is not None for e in cols["error"])
        geometry = [name for name in _GEOMETRY if name in cols]
        for k in range(n):
            if not geometry_finite({name: cols[name][k] for name in geometry}):
                non_finite.append(_where(cols, k, row0))
        for name in (*_DEPTH_BLOBS, "image"):
            if name not in cols:
                continue
            for k, blob in enumerate(cols[name]):
                if blob is None:  # rows with an error (or a degenerate alignment) carry no depth
                    continue
                where = _where(cols, k, row0)
                h, w = cols.get("height", [None] * n)[k], cols.get("width", [None] * n)[k]
                if name != "image" and cols.get("label_width", [None] * n)[k] is not None:  # stored size
                    h, w = cols.get("label_height", [None] * n)[k], cols["label_width"][k]
                if name == "image":
                    img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
                    if img is None:
                        bad[name] += 1
                        if bad[name] <= _MAX_LISTED:
                            report.problem(rel, f"image of {where} does not decode as JPEG/PNG")
                    else:
                        report.images += 1
                    continue
                try:
                    arr = decode_depth(blob)  # any codec, by its magic bytes
                except CodecError as exc:
                    bad[name] += 1
                    if bad[name] <= _MAX_LISTED:
                        report.problem(rel, f"{name} blob of {where} does not decode ({exc})")
                    continue
                report.blobs += 1
                if h is not None and w is not None and arr.shape != (h, w):
                    bad[name] += 1
                    if bad[name] <= _MAX_LISTED:
                        report.problem(
                            rel, f"{name} blob of {where} is {arr.shape[1]}x{arr.shape[0]}, the row says {w}x{h}"
                        )
        row0 += n
    for name, count in bad.items():
        if count > _MAX_LISTED:
            report.problem(rel, f"{count - _MAX_LISTED} more bad {name} blobs")
    if non_finite:
        report.problem(
            rel,
            f"{len(non_finite)} rows have non-finite or impossible geometry (K, distortion, T_ego_cam, T_world_ego "
            f"or frame_T_world_ego), e.g. {', '.join(non_finite[:3])}: readers give them no points; rebuild the scene",
        )
    return keys, errors


# --- verdict tables -----------------------------------------------------------------------------


def _verify_verdicts(
    out: Path | str, info: _Scene, entry: dict[str, Any], manifest_vsha: Any, fix: str, report: VerifyReport
) -> None:
    rel = entry["path"]
    rec = info.record
    recorded = (rec or {}).get("verdicts") or {}
    if rec is not None:
        keys = ("path", "rows", "bytes", "sha256", "verdict_sha256", *_COUNTS, "patterns", "rules")
        _compare_record(rel, entry, recorded, keys, report)
    if not _check_file(out, rel, entry, report):
        return
    pf = _open(out, rel, "verdicts", info.scene, report)
    if pf is None:
        return
    meta = _meta(pf) or {}
    vsha = meta.get("verdict_sha256")
    info.verdict_sha256, info.thresholds = vsha, meta.get("thresholds")
    if rec is not None and "thresholds" in recorded and recorded["thresholds"] != info.thresholds:
        report.problem(
            rel,
            f"judged with thresholds {info.thresholds}, its record says {recorded['thresholds']} (stale record: {fix})",
        )
    if manifest_vsha is not None and vsha != manifest_vsha:
        report.problem(
            rel,
            f"stale verdicts: judged with verdict_sha256 {_short(vsha)}, the manifest's is {_short(manifest_vsha)} "
            f"(other thresholds or rules); {fix}",
        )
    elif "verdict_sha256" in entry and vsha != entry["verdict_sha256"]:
        listed = _short(entry["verdict_sha256"])
        report.problem(
            rel, f"stale verdicts: judged with verdict_sha256 {_short(vsha)}, the manifest lists {listed}; {fix}"
        )
    if info.label_sha256 is not None and meta.get("label_sha256") not in (None, info.label_sha256):
        report.problem(
            rel,
            f"stale verdicts: judged labels of label_sha256 {_short(meta.get('label_sha256'))}, the shard's is "
            f"{_short(info.label_sha256)}; {fix}",
        )
    rows = pf.metadata.num_rows
    if "rows" in entry and rows != entry["rows"]:
        report.problem(rel, f"has {rows} rows, the manifest recorded {entry['rows']}")
    _schema_problems(rel, pf.schema_arrow, verdict_schema(), report)
    if not all(c in pf.schema_arrow.names for c in (*KEY, *VERDICT_FIELDS)):
        return
    try:
        table = pf.read(columns=[*KEY, *VERDICT_FIELDS])
    except Exception as exc:  # noqa: BLE001
        report.problem(rel, f"data pages do not read ({_why(exc)}); {fix}")
        return
    vrows = table.to_pylist()
    vkeys = [tuple(r[k] for k in KEY) for r in vrows]
    dups = [k for k, n in Counter(vkeys).items() if n > 1]
    if dups:
        report.problem(rel, f"{len(dups)} keys have two verdicts, e.g. {_key(dups[0])}; {fix}")
    if any(r["accepted"] is None or r["reasons"] is None or r["patterns"] is None for r in vrows):
        report.problem(rel, "null verdict values (accepted, reasons and patterns are never null)")
        return
    if info.keys is None:  # the shard could not be read (already a problem): counts from the record
        return
    shard_keys, verdict_keys = set(info.keys), set(vkeys)
    missing = [k for k in info.keys if k not in verdict_keys]
    extra = [k for k in vkeys if k not in shard_keys]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"no verdict for {len(missing)} rows of the shard (e.g. {_key(missing[0])})")
        if extra:
            parts.append(f"{len(extra)} verdicts of rows the shard does not hold (e.g. {_key(extra[0])})")
        report.problem(rel, f"stale verdicts: {'; '.join(parts)}; {fix}")
        return
    error_of = dict(zip(info.keys, info.errors or []))
    errors = [error_of[k] for k in vkeys]
    wrongly = sum(bool(r["accepted"]) and e for r, e in zip(vrows, errors))
    if wrongly:
        report.problem(rel, f"{wrongly} rows with an error are accepted; {fix}")
    counts = verdict_summary(vrows, errors)
    info.counts = counts
    if rec is not None:
        for key in (*_COUNTS, "patterns", "rules"):
            if key in recorded and recorded[key] != counts[key]:
                report.problem(
                    rel,
                    f"holds {key} {counts[key]}, its record says {recorded[key]} (stale record: {fix})",
                )


# --- totals, records, unknown files -------------------------------------------------------------


def _verify_totals(manifest: dict[str, Any], scenes: dict[str, _Scene], report: VerifyReport) -> None:
    """Manifest totals, patterns and rules against the sums over the verdict tables (a scene whose
    table could not be read counts with its record's numbers; it is a problem of its own)."""
    sums: Counter[str] = Counter()
    patterns: Counter[str] = Counter()
    rules: Counter[str] = Counter()
    images = 0
    for info in scenes.values():
        rec = info.record or {}
        counts = info.counts or rec.get("verdicts") or {}
        images += len(info.keys) if info.keys is not None else int((rec.get("shard") or {}).get("rows") or 0)
        for key in _COUNTS:
            sums[key] += int(counts.get(key) or 0)
        patterns.update(counts.get("patterns") or {})
        rules.update(counts.get("rules") or {})
    totals = manifest.get("totals")
    if not isinstance(totals, dict):
        report.problem(MANIFEST_NAME, "has no 'totals'; rebuild it with `labelgen build`")
        return
    failed = manifest.get("failed_scenes")
    expected = {
        "scenes": len(scenes),
        "images": images,
        **{k: sums[k] for k in _COUNTS},
        "failed_scenes": len(failed) if isinstance(failed, list) else 0,
    }
    for key, value in expected.items():
        if key in totals and totals[key] != value:
            report.problem(MANIFEST_NAME, f"totals.{key} is {totals[key]} but the build holds {value}")
    for key, counter in (("patterns", patterns), ("rules", rules)):
        got = manifest.get(key)
        # str keys: a corrupt page can decode to None entries, which must be reported, not crash the sort
        want = dict(sorted(((k, v) for k, v in counter.items() if v), key=lambda kv: str(kv[0])))
        if isinstance(got, dict) and {k: v for k, v in got.items() if v} != want:
            report.problem(MANIFEST_NAME, f"{key} {got} differ from the sums over the verdict tables {want}")


def _verify_hashes(out: Path | str, manifest: dict[str, Any], scenes: dict[str, _Scene], report: VerifyReport) -> None:
    """The manifest's label hash is that of its shards, and its thresholds those the verdict tables
    judged with under its verdict hash (the per-table verdict hashes are checked above)."""
    rewrite = f"rewrite the manifest from the records with `labelgen manifest {out}`"
    label_hashes = {info.label_sha256 for info in scenes.values() if info.label_sha256 is not None}
    if label_hashes and manifest.get("label_sha256") not in label_hashes:
        report.problem(
            MANIFEST_NAME,
            f"label_sha256 {_short(manifest.get('label_sha256'))} is the label hash of none of its shards "
            f"({', '.join(sorted(_short(h) for h in label_hashes))}); {rewrite}",
        )
    judged = [i for i in scenes.values() if i.verdict_sha256 is not None]
    if judged and manifest.get("verdict_sha256") not in {i.verdict_sha256 for i in judged}:
        report.problem(
            MANIFEST_NAME,
            f"verdict_sha256 {_short(manifest.get('verdict_sha256'))} is the verdict hash of none of its verdict "
            f"tables (an edited manifest, or every table is stale); {rewrite}",
        )
    same = [i for i in judged if i.verdict_sha256 == manifest.get("verdict_sha256")]
    listed = manifest.get("thresholds")
    differ = [i for i in same if i.thresholds != listed]
    if differ:
        first = differ[0]
        if isinstance(listed, dict) and isinstance(first.thresholds, dict):
            keys = sorted(k for k in set(listed) | set(first.thresholds) if listed.get(k) != first.thresholds.get(k))
            what = ", ".join(f"{k} {listed.get(k)!r} (judged: {first.thresholds.get(k)!r})" for k in keys)
        else:
            what = f"{listed!r} (judged: {first.thresholds!r})"
        report.problem(
            MANIFEST_NAME,
            f"thresholds {what} differ from those {len(differ)} verdict table(s) were judged with under its "
            f"verdict_sha256 (their metadata), e.g. verdicts/{shard_name(first.scene)}.parquet; {rewrite}",
        )
    elif judged and not same and manifest.get("thresholds") not in [i.thresholds for i in judged]:
        report.problem(
            MANIFEST_NAME,
            f"thresholds {manifest.get('thresholds')} are those of no verdict table; {rewrite}",
        )


def _verify_records(out: Path | str, manifest: dict[str, Any], scenes: dict[str, _Scene], report: VerifyReport) -> None:
    """Every record is reflected in the manifest (built scenes listed, failed scenes in failed_scenes)."""
    folder = storage.join(out, RECORDS_DIR)
    if not storage.is_dir(folder):
        report.problem(RECORDS_DIR, "missing: a build folder of this schema has OUT/records (re-run the build)")
        return
    failed = {f.get("scene") for f in manifest.get("failed_scenes") or [] if isinstance(f, dict)}
    recorded_failed: set[str] = set()
    for name in storage.list_names(folder, ".json", hidden=True):
        path = storage.join(folder, name)
        rel = _rel(out, path)
        try:
            rec = json.loads(storage.read_bytes(path))
        except (OSError, ValueError) as exc:
            if name[: -len(".json")] not in {shard_name(s) for s in scenes}:  # else already reported
                report.problem(rel, f"unreadable JSON ({exc}); delete it and re-run the build to redo the scene")
            continue
        scene = rec.get("scene") if isinstance(rec, dict) else None
        if not isinstance(scene, str) or name != f"{shard_name(scene)}.json":
            report.problem(rel, "not a labelgen scene record (or not at its scene's name); delete it and re-run")
            continue
        if rec.get("status") == "built":
            if scene not in scenes:
                report.problem(rel, f"scene {scene!r} is built but not in the manifest (rewrite it: `labelgen build`)")
        else:
            recorded_failed.add(scene)
            if scene not in failed:
                report.problem(rel, f"scene {scene!r} failed but the manifest does not list it in failed_scenes")
    for scene in sorted(s for s in failed - recorded_failed if isinstance(s, str)):
        if scene not in scenes:
            report.problem(MANIFEST_NAME, f"failed scene {scene!r} has no failed record in {RECORDS_DIR}/")


def _unknown_files(
    out: Path | str, folder: str, named: set[Path | str], scenes: dict[str, _Scene], report: VerifyReport
) -> None:
    base = storage.join(out, folder)
    if not storage.is_dir(base):
        if folder == "verdicts" and scenes:
            report.problem(folder, "missing: a build folder of this schema has OUT/verdicts (re-run the build)")
        return
    for name in storage.list_names(base, ".parquet", hidden=True):
        extra = storage.join(base, name)
        if (extra.resolve() if isinstance(extra, Path) else extra) in named:
            continue
        what = "unknown shard" if folder == "shards" else "unknown verdict table"
        try:
            meta = _meta(_parquet(extra))
        except Exception as exc:  # noqa: BLE001 - a foreign or broken file is a finding, not a crash
            why = f"not a readable Parquet file ({type(exc).__name__})"
        else:
            if meta is None:
                why = "a foreign Parquet file (no labelgen metadata)"
            else:
                scene = meta.get("scene")
                kind = {"labels": "label shard", "verdicts": "verdict table"}.get(meta.get("kind"), "file")
                why = f"a labelgen {kind} of scene {scene!r}"
                if scene in scenes:
                    why += f", a second file of a scene the manifest lists in {scenes[scene].shard_rel}"
        report.problem(
            _rel(out, extra),
            f"{what}: not named in the manifest ({why}); left from another build? remove it, or rebuild the "
            "manifest with `labelgen build`",
        )


# --- helpers ------------------------------------------------------------------------------------


def _rel(out: Path | str, path: Path | str) -> str:
    try:
        return str(path.relative_to(out)) if isinstance(path, Path) else storage.relative(path, out)
    except ValueError:
        return str(path)


def _strip_path(message: str, path: Path | str) -> str:
    """``check_schema``'s message without its leading ``<path>: `` (a Problem names the file)."""
    prefix = f"{path}: "
    return message[len(prefix) :] if message.startswith(prefix) else message


def _why(exc: BaseException) -> str:
    """An exception as one line (pyarrow's messages span several)."""
    text = "".join(c if c.isprintable() else " " for c in str(exc))
    return f"{type(exc).__name__}: {' '.join(text.split())}"


def _short(value: Any) -> str:
    return f"{value[:12]}..." if isinstance(value, str) and len(value) > 16 else repr(value)


def _key(key: tuple[Any, ...]) -> str:
    return f"scene {key[0]} frame {key[1]} camera {key[2]}"


def _where(cols: dict[str, list], k: int, row0: int) -> str:
    parts = [f"row {row0 + k}"]
    if "frame_index" in cols:
        parts.append(f"frame {cols['frame_index'][k]}")
    if "camera" in cols:
        parts.append(f"camera {cols['camera'][k]}")
    return " ".join(parts)
