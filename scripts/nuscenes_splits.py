"""Write labelgen/adapters/nuscenes_splits.json: the official nuScenes scene lists, from the devkit.

The nuScenes devkit (``nuscenes-devkit``) defines the official splits in ``nuscenes/utils/splits.py``
(``train`` is the sorted union of its ``train_detect`` and ``train_track`` halves). This script takes
the five lists labelgen's nuScenes adapter offers (``train`` 700, ``val`` 150, ``test`` 150,
``mini_train`` 8, ``mini_val`` 2) from the installed devkit (``create_splits_scenes()``) and writes
them with their source: the devkit's version, the file and its sha256. It is run once, when the
devkit's lists change (they have not since v1.0); labelgen never imports the devkit at run time.

    .venv/bin/python scripts/nuscenes_splits.py
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

SPLITS = ("train", "val", "test", "mini_train", "mini_val")
OUT = Path(__file__).resolve().parents[1] / "labelgen" / "adapters" / "nuscenes_splits.json"
EXPECTED = {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    from importlib import metadata

    try:
        from nuscenes.utils import splits as devkit_splits
    except ImportError as exc:
        raise SystemExit(f"the nuScenes devkit is needed: pip install nuscenes-devkit ({exc})") from None
    version = metadata.version("nuscenes-devkit")
    splits_py = Path(devkit_splits.__file__)
    every = devkit_splits.create_splits_scenes()
    lists = {name: list(every[name]) for name in SPLITS}
    counts = {k: len(v) for k, v in lists.items()}
    if counts != EXPECTED:
        raise SystemExit(f"{splits_py}: split sizes {counts}, expected {EXPECTED}")
    data = {
        "source": {
            "package": "nuscenes-devkit",
            "version": version,
            "file": "nuscenes/utils/splits.py",
            "sha256": hashlib.sha256(splits_py.read_bytes()).hexdigest(),
            "url": "https://github.com/nutonomy/nuscenes-devkit/blob/master/python-sdk/nuscenes/utils/splits.py",
            "written_by": "scripts/nuscenes_splits.py",
        },
        "versions": {
            "train": "v1.0-trainval",
            "val": "v1.0-trainval",
            "test": "v1.0-test",
            "mini_train": "v1.0-mini",
            "mini_val": "v1.0-mini",
        },
        "splits": {name: lists[name] for name in SPLITS},
    }
    args.out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()) + f" (nuscenes-devkit {version})")


if __name__ == "__main__":
    main()
