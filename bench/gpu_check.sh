#!/usr/bin/env bash
# GPU check for the MoGe-2 backend and the pipelined scene loop. Run from anywhere:
#
#   bash bench/gpu_check.sh                 # on the GPU machine, ~3-5 min (H100)
#   DEVICE=cpu bash bench/gpu_check.sh      # smoke test of the script itself on CPU (tiny model only)
#
# What it does:
#   1. builds two randomly initialised MoGe-2 checkpoints in MoGe's own format ({"model_config", "model"}):
#      a tiny one (ViT-S, 16-64 tokens) and a full-size ViT-L one with MoGe-2's published architecture
#      (configs/train/v2.json of microsoft/MoGe, plus the normal head of the -normal release). Random
#      weights cost exactly the compute of the real ones, so images/s is MoGe-2's real throughput;
#   2. generates one demo world (2 scenes x 10 samples x 6 cameras, 480x270);
#   3. bench/pipeline.py: model-only vs full-pipeline images/s for each model (fp16 and fp32 for ViT-L),
#      and the per-stage costs with ViT-L.
# Environment:
#   PY          python to use (default .venv/bin/python if present, else python3); needs a CUDA torch,
#               labelgen's dependencies, and the moge + utils3d packages (pure Python)
#   GPU_PYDEPS  optional folder (relative to the repo) holding moge/ and utils3d/ copied from a dev venv
#               (cp -r .venv/lib/python3.11/site-packages/{moge,utils3d} build/gpu_pydeps/); put on PYTHONPATH
#   WORK        scratch folder (default $OUT/labelgen-gpu-check or /tmp/labelgen-gpu-check)
#   BATCH       batch size (default 8)
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PY:-}" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
DEVICE=${DEVICE:-cuda}
BATCH=${BATCH:-8}
WORK=${WORK:-${OUT:-/tmp}/labelgen-gpu-check}
export PYTHONPATH="$PWD${GPU_PYDEPS:+:$PWD/$GPU_PYDEPS}${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$WORK"
echo "== machine"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "nvidia-smi: not available"
nproc

echo "== checkpoints + demo world (in $WORK)"
"$PY" - "$WORK" "$DEVICE" <<'EOF'
import sys
import time
from pathlib import Path

import torch

work, device = Path(sys.argv[1]), sys.argv[2]
print("torch", torch.__version__, "| cuda available:", torch.cuda.is_available(),
      "|", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU")
if device.startswith("cuda") and not torch.cuda.is_available():
    sys.exit("torch sees no CUDA GPU: install a CUDA build of torch (or run with DEVICE=cpu for a smoke test)")
from labelgen.depth.moge import _import_moge_v2

MoGeV2 = _import_moge_v2()


def stack(dims, out, blocks):
    return {"dim_in": dims, "dim_out": out, "dim_res_blocks": dims, "num_res_blocks": blocks,
            "res_block_in_norm": "none", "res_block_hidden_norm": "none",
            "resamplers": ["conv_transpose"] * 3 + ["bilinear"]}


def config(backbone, feat, layers, dims, tokens, normal):
    cfg = {
        "encoder": {"backbone": backbone, "intermediate_layers": layers, "dim_out": dims[0]},
        "neck": {**stack(dims, None, [0, 2, 2, 2, 0]), "dim_in": [dims[0] + 2, 2, 2, 2, 2]},
        "points_head": stack(dims, [None, None, None, None, 3], [0, 1, 1, 1, 0]),
        "mask_head": stack(dims, [None, None, None, None, 1], [0, 1, 1, 1, 0]),
        "scale_head": {"dims": [feat, feat, feat, 1]},
        "remap_output": "exp",
        "num_tokens_range": tokens,
    }
    if normal:
        cfg["normal_head"] = stack(dims, [None, None, None, None, 3], [0, 1, 1, 1, 0])
    return cfg


models = {"tiny-moge2.pt": config("dinov2_vits14", 384, [2, 5, 8, 11], [32, 16, 16, 8, 8], [16, 64], False)}
if device != "cpu":
    models["moge2-vitl-random.pt"] = config(
        "dinov2_vitl14", 1024, [5, 11, 17, 23], [1024, 256, 128, 64, 32], [1200, 3600], True
    )
for name, cfg in models.items():
    path = work / name
    if path.exists():
        continue
    t0 = time.perf_counter()
    torch.manual_seed(0)
    net = MoGeV2(**cfg)
    torch.save({"model_config": cfg, "model": net.state_dict()}, path)
    n = sum(p.numel() for p in net.parameters())
    print(f"{name}: {n / 1e6:.1f} M parameters, built and saved in {time.perf_counter() - t0:.1f} s")

if not (work / "world" / "world").exists():
    from labelgen.synthetic import generate_world

    info = generate_world(work / "world", scenes=2, samples=10, seed=0, inject=True)
    print("demo world:", info.root, len(info.scenes), "scenes,", info.images, "images")
EOF
ROOT="$WORK/world/world"

echo "== tiny MoGe-2 (plumbing on $DEVICE)"
"$PY" bench/pipeline.py --root "$ROOT" --model "moge:$WORK/tiny-moge2.pt" --device "$DEVICE" --batch-size "$BATCH" --repeat 1
if [ "$DEVICE" != "cpu" ]; then
  echo "== MoGe-2 ViT-L (random weights), fp16, resolution_level 9 (3600 tokens)"
  "$PY" bench/pipeline.py --root "$ROOT" --model "moge:$WORK/moge2-vitl-random.pt" --device "$DEVICE" --fp16 \
    --batch-size "$BATCH" --repeat 2 --stages
  echo "== MoGe-2 ViT-L (random weights), fp32"
  "$PY" bench/pipeline.py --root "$ROOT" --model "moge:$WORK/moge2-vitl-random.pt" --device "$DEVICE" \
    --batch-size "$BATCH" --repeat 1
fi
echo "== done"
