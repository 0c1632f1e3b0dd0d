#!/usr/bin/env bash
# Create .venv and install labelgen for development: the `dev` extra (test tools plus every runtime
# extra, see pyproject.toml) and the `reference` extra without dependencies. Idempotent; safe to re-run.
#   TORCH_SPEC   torch requirement to pre-install (default: torch==2.13.0 on machines without an
#                NVIDIA GPU, i.e. the CPU build; on GPU machines bring your own CUDA torch first)
#   PYTHON       interpreter to create the venv with (default: python3)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip -q --disable-pip-version-check)
# System packages for the optional parts that the tests cover: Chromium and its driver render and
# drive the audit report (headless screenshot and interaction tests), libusb-1.0 is needed by open3d
# (labelgen[viz]) to import.
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1 || ! ldconfig -p | grep -q libusb-1.0; then
    echo "setup: installing chromium, chromium-driver and libusb-1.0-0 (apt)" >&2
    if ! { apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver libusb-1.0-0 >/dev/null; }; then
      echo "setup: WARNING: apt-get could not install chromium/chromium-driver/libusb-1.0-0; the audit browser and open3d tests will be skipped" >&2
    fi
  fi
elif ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
  echo "setup: chromium or chromedriver not found (not root): the audit browser tests will be skipped" >&2
fi
stamp="$VENV/.labelgen-setup"
want="$(sha256sum pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
"${PIP[@]}" install -U pip >/dev/null
# torch first: `pip install torch` (what the torch extra would do) pulls the multi-GB CUDA build.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  if [ -z "${TORCH_SPEC:-}" ]; then
    if command -v nvidia-smi >/dev/null 2>&1; then TORCH_SPEC="torch>=2.1"; else TORCH_SPEC="torch==2.13.0"; fi
  fi
  echo "setup: installing $TORCH_SPEC" >&2
  "${PIP[@]}" install "$TORCH_SPEC"
fi
"${PIP[@]}" install -e ".[dev]"
# The reference implementations (pyproject.toml's `reference` extra) come without their
# dependencies: nuscenes-devkit pins opencv-python (which would clash with opencv-python-headless)
# and numpy<2, dlr-moge's are its demo's. The modules they import are in the `test` extra.
mapfile -t reference < <("$VENV/bin/python" - <<'EOF'
import sys

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib
with open("pyproject.toml", "rb") as f:
    print("\n".join(tomllib.load(f)["project"]["optional-dependencies"]["reference"]))
EOF
)
if [ "${#reference[@]}" = 0 ]; then
  echo "setup: error: could not read the reference extra from pyproject.toml" >&2
  exit 1
fi
"${PIP[@]}" install --no-deps "${reference[@]}"
echo "$want" > "$stamp"
