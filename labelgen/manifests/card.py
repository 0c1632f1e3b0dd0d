"""The dataset card ``OUT/README.md``: a build folder that loads where people load datasets.

Public: :func:`render_card`, :func:`write_card`, :func:`is_labelgen_card`, :func:`hf_split`,
``CARD_NAME``, ``CARD_MARKER``.

The card is a Hugging Face dataset card: YAML front matter whose ``configs`` point
``datasets.load_dataset(OUT)`` at the label shards (config ``labels``, the default) and at the
verdict tables (config ``verdicts``), so nothing else in the folder (``OUT/audit/`` pictures,
records, the manifest) is taken for data; the licence as a Hub licence id; tags. Its body documents
the features (generated from :data:`labelgen.manifests.schema.LABEL_COLUMNS` and
``VERDICT_COLUMNS``), the join key, the depth encoding of each blob column in this build and how to
decode it, and the licence the labels inherit from their source data.

:func:`labelgen.manifests.manifest.write_manifest` writes the card with every manifest (build,
re-judging, upgrade, ``labelgen manifest``), atomically, before the manifest. The card depends only
on the labels (dataset, split, counts of scenes and images, codecs, licence, label hash), not on the
verdicts, so re-judging leaves the file as it is. It ends with a marker line carrying the sha256 of
the text above it: labelgen rewrites only a card that it wrote and nobody changed since; a
``README.md`` without the marker, or edited, is left alone with a warning (delete it to get a
fresh card).
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Mapping
from typing import Any

import pyarrow as pa

from labelgen import storage
from labelgen.manifests.schema import KEY, LABEL_COLUMNS, VERDICT_COLUMNS, Column
from labelgen.text import plural

__all__ = ["render_card", "write_card", "is_labelgen_card", "hf_split", "CARD_NAME", "CARD_MARKER"]

CARD_NAME = "README.md"
CARD_MARKER = "<!-- labelgen dataset card"
_MARKER_RE = re.compile(r"\n<!-- labelgen dataset card; sha256 ([0-9a-f]{64}) of the text above[^\n]*-->\n?$")

log = logging.getLogger(__name__)

# Codec of each blob column: what a value is and how to decode it (docs/schema.md "Depth encoding").
_CODEC_DOCS: dict[str, str] = {
    "png16": "PNG, 16-bit grey, of `round(depth_m * 256)`; 0 = no value. Any PNG reader opens it: divide by 256",
    "jpegls": "JPEG-LS lossless of the same uint16 `round(depth_m * 256)` as png16; needs imagecodecs",
    "jpegxl": "JPEG-XL lossless of the same uint16 `round(depth_m * 256)` as png16; needs imagecodecs",
    "log16": "`LGlog16\\0` header (float32 near, far), then PNG-16 of log-spaced `q` (0 = none); labelgen decodes it",
    "lerc": "`LGlnlrc\\0` header, then LERC2 of `ln(depth_m)` (max error 5e-4); labelgen or imagecodecs decode it",
    "sparse-u16": "the occupied pixels only: `LGspu16\\0` header, then zstd of the pixel indices and "
    "`round(depth_m * 256)` as uint16; `labelgen.manifests.codec.decode_depth` gives the dense image",
}
_SPLIT_WORDS = {
    "train": ("train", "training", "mini_train", "train_overfit"),
    "validation": ("val", "validation", "mini_val"),
    "test": ("test", "testing"),
}
_DATA_TAGS = {"nuscenes": "nuscenes", "kitti": "kitti", "ddad": "ddad", "waymo": "waymo", "openscene": "nuplan"}


def hf_split(split: str | None) -> str:
    """The ``datasets`` split name of a build's split: ``train``, ``validation`` or ``test`` by
    its name (nuScenes ``val`` and ``mini_val`` -> ``validation``), ``train`` for anything else
    (e.g. ``v1.0-mini``: every scene of the table folder)."""
    word = (split or "").strip().lower()
    for name, words in _SPLIT_WORDS.items():
        if word in words:
            return name
    return "train"


def _q(value: Any) -> str:
    """A YAML scalar: JSON strings are valid YAML double-quoted scalars."""
    return json.dumps(value, ensure_ascii=False)


def _type_name(tp: pa.DataType) -> str:
    if pa.types.is_fixed_size_list(tp):
        return f"list<{_type_name(tp.value_type)}>[{tp.list_size}]"
    if pa.types.is_list(tp):
        return f"list<{_type_name(tp.value_type)}>"
    return {"double": "float64", "bool": "bool"}.get(str(tp), str(tp))


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _patterns_doc() -> str:
    """The ``patterns`` column's meaning, listing every pattern the filter can attribute (from
    :data:`labelgen.filters.rules.PATTERN_NAMES`, so a new pattern shows up here)."""
    from labelgen.filters.rules import PATTERN_NAMES, RULE_PATTERNS

    def rules_of(p: str) -> str:
        return ", ".join(f"`{r}`" for r, ps in RULE_PATTERNS.items() if p in ps)

    items = "; ".join(f"`{p}` {name} (rules {rules_of(p)})" for p, name in PATTERN_NAMES.items())
    return (
        f"the failure patterns a rejection is attributed to: {items}. (a)-(e) are DVGT's; `collapse` is "
        "labelgen's own (labelgen docs/filters.md)"
    )


def _split_doc(split: str | None) -> str:
    here = f"; in this build `{split}`" if split else ""
    return (
        "the split the build selected (`labelgen build --split`); with the default split (nuScenes' `all`) it is "
        f"the table folder, e.g. `v1.0-mini`, not a train/val name (labelgen docs/splits.md){here}"
    )


def _feature_table(columns: tuple[Column, ...], docs: dict[str, str] | None = None) -> list[str]:
    """The features of ``columns``; ``docs`` replaces a column's generic meaning (by name)."""
    lines = ["| column | type | role | unit | meaning |", "|---|---|---|---|---|"]
    for c in columns:
        doc = (docs or {}).get(c.name, c.doc) + (" (never null)" if c.required else "")
        lines.append(f"| `{c.name}` | {_type_name(c.type)} | {c.role} | {_cell(c.unit)} | {_cell(doc.strip())} |")
    return lines


def _size_category(images: int) -> str:
    for bound, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")):
        if images < bound:
            return name
    return "1M<n<10M" if images < 10_000_000 else "10M<n<100M"


def _licence_text(licence: Mapping[str, Any] | None) -> list[str]:
    if not licence:
        return [
            "The licence of the source data is not recorded in this build's manifest. Labels derived from a",
            "dataset inherit its licence: check the terms of the data the build read before sharing them.",
        ]
    name, url, data = licence.get("name", "?"), licence.get("url", ""), licence.get("data", "the source data")
    lines = [f"The labels are derived from **{data}**, whose licence is **[{name}]({url})**."]
    hf_id = str(licence.get("hf_id", ""))
    if hf_id.startswith("cc-by-nc-sa"):
        lines += [
            "Depth labels, projected LiDAR, poses and metrics computed from that data are an adaptation of it, so",
            f"they carry the same licence ({name}): attribution to the dataset's authors, non-commercial use only,",
            "and any further adaptation shared under the same terms.",
        ]
    elif hf_id == "other":
        lines += [
            f"These labels are derived data under that dataset's own terms ({name}); read them before using or",
            "sharing the labels: they apply to these files as to the data they come from.",
        ]
    else:
        return [*lines, f"The labels carry the same licence ({name})."]
    lines += [
        "",
        "labelgen itself (the code that made the labels) is Apache-2.0; that licence does not extend to data it",
        "derives from a dataset.",
    ]
    return lines


def render_card(manifest: Mapping[str, Any], codecs: Mapping[str, str] | None = None) -> str:
    """The card of a build with ``manifest`` (``build_manifest``'s dict) whose blob columns use
    ``codecs`` (``{"depth": ..., "lidar_depth": ...}``, from a shard's metadata; ``None``: unknown).
    Ends with the marker line; deterministic (same input, same text)."""
    dataset = str(manifest.get("dataset") or "unknown")
    split = manifest.get("split")
    selection = manifest.get("selection") or {}
    version = selection.get("version") if isinstance(selection, dict) else None
    totals = manifest.get("totals") or {}
    scenes, images = int(totals.get("scenes") or 0), int(totals.get("images") or 0)
    licence = manifest.get("licence") if isinstance(manifest.get("licence"), dict) else None
    hf_id = str((licence or {}).get("hf_id") or "other")
    synthetic = bool(licence) and licence.get("hf_id") == "apache-2.0" and "synthetic" in str(licence.get("data"))
    name_parts = [str(p) for p in (version, split if split != version else None) if p]
    source = f"the labelgen synthetic world ({dataset} layout)" if synthetic else dataset
    pretty = f"labelgen depth labels: {source}" + (f" {' '.join(name_parts)}" if name_parts else "")
    hsplit = hf_split(split)

    front = ["---", f"pretty_name: {_q(pretty)}", f"license: {hf_id}"]
    if hf_id == "other":
        terms = (licence or {}).get("terms") or "unknown"
        front += [f"license_name: {_q(terms)}"]
        if (licence or {}).get("url"):
            front += [f"license_link: {_q(licence['url'])}"]
    tags = ["depth-estimation", "monocular-depth", "lidar", "autonomous-driving", "labelgen"]
    if dataset in _DATA_TAGS:
        tags.append(_DATA_TAGS[dataset])
    if synthetic:
        tags.append("synthetic")
    front += ["tags:", *(f"- {t}" for t in tags), "task_categories:", "- depth-estimation"]
    front += ["size_categories:", f"- {_size_category(images)}"]
    front += [
        "configs:",
        "- config_name: labels",
        "  data_files:",
        f"  - split: {hsplit}",
        "    path: shards/*.parquet",
        "  default: true",
        "- config_name: verdicts",
        "  data_files:",
        f"  - split: {hsplit}",
        "    path: verdicts/*.parquet",
        "---",
    ]

    key = ", ".join(KEY)
    codec_of = dict(codecs or {})
    body = [
        "",
        f"# {pretty}",
        "",
        f"Dense metric depth labels for the camera images of **{source}**"
        + (f" ({version}" + (f", split `{split}`" if split and split != version else "") + ")" if version else "")
        + f": {plural(scenes, 'scene')}, {plural(images, 'image')}. Each image has the aligned dense depth of a monocular depth model",
        "(scale and shift fitted to the projected LiDAR), the projected LiDAR itself, the camera geometry, the",
        "alignment and quality metrics, and a filter verdict. Written by",
        f"[labelgen](https://pypi.org/project/labelgen/) {manifest.get('labelgen_version', '')} "
        f"(label hash `{str(manifest.get('label_sha256') or '')[:16]}`); `manifest.json` lists every file",
        "with its size and sha256 and the full configuration.",
        "",
        "## Loading",
        "",
        "```python",
        "from datasets import load_dataset",
        "",
        f'labels = load_dataset("OUT", split="{hsplit}")  # the label rows (config "labels", the default)',
        f'verdicts = load_dataset("OUT", "verdicts", split="{hsplit}")  # accepted / reasons / patterns per image',
        "```",
        "",
        "`OUT` is this folder (or its Hub repository id). The configs read only `shards/*.parquet` and",
        "`verdicts/*.parquet`; `manifest.json`, `records/` and an audit report in `audit/` are not data.",
        "pandas, polars, DuckDB and pyarrow read the same files directly:",
        "",
        "```python",
        "import pandas as pd",
        "",
        f"KEY = {list(KEY)!r}",
        'df = pd.read_parquet("OUT/shards").merge(pd.read_parquet("OUT/verdicts"), on=KEY)',
        "accepted = df[df.accepted]",
        "```",
        "",
        "```sql",
        f"SELECT * FROM 'OUT/shards/*.parquet' JOIN 'OUT/verdicts/*.parquet' USING ({key}) WHERE accepted;",
        "```",
        "",
        "## Join key",
        "",
        f"Both configs are keyed by **`({key})`**, unique within the build: one verdict row per label row.",
        "The verdicts depend on the filter thresholds and are rewritten when the build is re-judged; the label",
        "rows are not. A row with an `error` has identity and geometry but no labels (its verdict is not",
        "accepted).",
        "",
        "## Depth encoding",
        "",
        "Depth is camera-frame **z in metres** (not range); **0 means no value**. The blob columns of this build:",
        "",
        "| column | codec | blob |",
        "|---|---|---|",
    ]
    for column, meaning in (("depth", "aligned dense depth"), ("lidar_depth", "projected LiDAR")):
        codec = codec_of.get(column)
        doc = _CODEC_DOCS.get(str(codec), "recorded in each shard's Parquet metadata (`labelgen` key, `codecs`)")
        body.append(f"| `{column}` ({meaning}) | `{codec or 'see the shard metadata'}` | {_cell(doc)} |")
    body += [
        "",
        "Each image is `label_width x label_height` (null: `width x height`) with intrinsics `K_label` (null:",
        "`K`). Every shard records the codec of both columns in its metadata;",
        "`labelgen.manifests.codec.decode_depth(blob)` decodes every codec (by the blob's magic bytes). A PNG-16",
        "blob with OpenCV or Pillow:",
        "",
        "```python",
        "import io",
        "",
        "import cv2",
        "import numpy as np",
        "from PIL import Image",
        "",
        "row = labels[0]",
        'depth = cv2.imdecode(np.frombuffer(row["depth"], np.uint8), cv2.IMREAD_UNCHANGED) / 256.0  # metres, 0 = none',
        'depth = np.asarray(Image.open(io.BytesIO(row["depth"])), dtype=np.float64) / 256.0  # the same with Pillow',
        "",
        "from labelgen.manifests.codec import decode_depth",
        "",
        'lidar = decode_depth(row["lidar_depth"])  # float32 metres, any codec (sparse-u16 included)',
        "```",
        "",
        "With labelgen, which joins the verdicts, checks the files against the manifest and reads blobs lazily:",
        "",
        "```python",
        "from labelgen.reader import LabelSet",
        "",
        'labels = LabelSet("OUT")',
        "for row in labels.rows(accepted=True):",
        "    depth = labels.decode_depth(row)  # (label_height, label_width) float32 metres, 0 = none",
        "    lidar = labels.decode_lidar(row)",
        "    points = labels.point_map(row)  # metres, in the scene's reference frame",
        "```",
        "",
        "## Licence",
        "",
        *_licence_text(licence),
        "",
        "## Features",
        "",
        f"Config `labels` (`shards/*.parquet`), one row per image ({len(LABEL_COLUMNS)} columns). Transforms are",
        "row-major 4x4 `T_<to>_<from>` (`p_to = T @ p_from`); cameras use OpenCV axes (x right, y down, z forward);",
        "timestamps are microseconds.",
        "",
        *_feature_table(LABEL_COLUMNS, {"split": _split_doc(split)}),
        "",
        f"Config `verdicts` (`verdicts/*.parquet`), one row per label row ({len(VERDICT_COLUMNS)} columns):",
        "",
        *_feature_table(VERDICT_COLUMNS, {"patterns": _patterns_doc()}),
        "",
    ]
    text = "\n".join(front + body)
    digest = hashlib.sha256(text.encode()).hexdigest()
    return (
        text + f"\n{CARD_MARKER}; sha256 {digest} of the text above. labelgen rewrites this file while it is "
        "unchanged; once edited it is left alone (delete it for a fresh card). -->\n"
    )


def is_labelgen_card(text: str) -> bool:
    """Whether ``text`` is a card labelgen wrote and nobody changed: its last line is the marker and
    the marker's sha256 is that of the text before it."""
    m = _MARKER_RE.search(text)
    if m is None:
        return False
    return hashlib.sha256(text[: m.start()].encode()).hexdigest() == m.group(1)


def _codecs(out: storage.Location, manifest: Mapping[str, Any]) -> dict[str, str] | None:
    """The blob codecs recorded in the footer of the manifest's first shard (``None`` if none)."""
    from labelgen.manifests.shards import read_shard_info, shard_codecs

    for entry in manifest.get("shards") or []:
        if isinstance(entry, dict) and isinstance(entry.get("path"), str):
            try:
                return shard_codecs(read_shard_info(storage.join(out, entry["path"])).meta)
            except Exception:  # an unreadable shard: the card says where the codecs are recorded
                return None
    return None


def write_card(out: storage.Location | str, manifest: Mapping[str, Any]) -> bool:
    """Write ``OUT/README.md`` for ``manifest`` unless a file there was not written by labelgen
    (or was edited since): that one is left as it is, with a warning on the ``labelgen`` logger.
    Returns whether the file now holds the current card. Atomic (temporary, fsync, rename); an
    unchanged card is not rewritten."""
    from labelgen.manifests.shards import atomic_write_bytes

    out = storage.location(out)
    path = storage.join(out, CARD_NAME)
    text = render_card(manifest, _codecs(out, manifest))
    try:
        existing = storage.read_bytes(path).decode("utf-8", errors="replace")
    except FileNotFoundError:
        existing = None
    if existing == text:
        return True
    if existing is not None and not is_labelgen_card(existing):
        log.warning(
            "%s was not written by labelgen or was edited since; left as it is (delete it, or merge the configs, "
            "license and features of a fresh card: `labelgen manifest %s` writes one after it is removed)",
            path,
            out,
        )
        return False
    atomic_write_bytes(path, text.encode())
    return True
