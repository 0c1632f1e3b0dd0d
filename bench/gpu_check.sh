#!/usr/bin/env bash
# GPU check of the pipeline with MoGe-2-sized compute. Run from anywhere:
#
#   bash bench/gpu_check.sh            # on a GPU machine: ~5-8 min on one H100 (world generation included)
#   bash bench/gpu_check.sh --smoke    # CPU, tiny network and world, ~1 min: checks the script itself
#
# What it measures (every table is printed with the command that made it):
#   1. a randomly initialised ViT-L/14 (24 blocks, width 1024, 16 heads, MLP 4096: MoGe-2's backbone) at
#      3,600 tokens (input 630 x 1120 for 16:9 images, MoGe-2's resolution_level 9), plus a small conv head
#      to a dense depth + mask output, built with plain torch here and saved as TorchScript (fp16 on the
#      GPU). Random weights do exactly the arithmetic of trained ones, so images/s is the real cost of the
#      backbone; it runs through labelgen's TorchScript backend, which resizes the outputs back to the image
#      size with torch on the GPU (labelgen.depth.torchscript_backend);
#   2. model-only vs full-pipeline images/s (bench/pipeline.py) on a 1600x900 demo world, labels stored at
#      label_long_side = 518 and at full resolution;
#   3. the finish pool's scaling: full-pipeline images/s with LABELGEN_FINISH_THREADS = 1, 2, 4, 8;
#   4. the per-stage CPU table (bench/pipeline.py --stages-only --one-core) with this model;
#   5. the same network exported to ONNX, through labelgen's ONNX backend with its outputs decoded and
#      resized on the GPU (IO binding + DLPack + torch) and on the host (cv2): images/s and host CPU of
#      each (needs onnxruntime-gpu; skipped, and said so, when onnxruntime has no CUDA provider).
# The MoGe-2 backend itself (moge:PATH) needs the moge package and a checkpoint; when MOGE is set to a
# checkpoint path it is measured too (model-only vs pipeline).
#
# Environment:
#   PY      python to use (default .venv/bin/python if present, else python3); needs torch (CUDA build on a GPU)
#   WORK    scratch folder (default $OUT/labelgen-gpu-check, or /tmp/labelgen-gpu-check)
#   BATCH   batch size (default 8; 2 with --smoke)
#   DEVICE  cuda (default) or cpu; --smoke forces cpu
#   MOGE    optional MoGe-2 checkpoint (model.pt) to measure through the moge: backend as well
set -euo pipefail
cd "$(dirname "$0")/.."
SMOKE=0
for arg in "$@"; do
  case "$arg" in
    --smoke) SMOKE=1 ;;
    *) echo "unknown argument: $arg (use --smoke)" >&2; exit 2 ;;
  esac
done
if [ -z "${PY:-}" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
DEVICE=${DEVICE:-cuda}
BATCH=${BATCH:-8}
if [ "$SMOKE" = 1 ]; then DEVICE=cpu; BATCH=2; fi
WORK=${WORK:-${OUT:-/tmp}/labelgen-gpu-check}
[ "$SMOKE" = 1 ] && WORK="$WORK-smoke"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$WORK"
run() { echo "+ $*" >&2; "$@"; }

echo "== machine"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "nvidia-smi: not available"
echo "CPU cores: $(nproc)"

echo "== network + demo world (in $WORK)"
"$PY" - "$WORK" "$DEVICE" "$SMOKE" <<'EOF'
import json
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

work, device, smoke = Path(sys.argv[1]), sys.argv[2], sys.argv[3] == "1"
print("torch", torch.__version__, "| cuda available:", torch.cuda.is_available(),
      "|", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU")
if device.startswith("cuda") and not torch.cuda.is_available():
    sys.exit("torch sees no CUDA GPU: install a CUDA build of torch (or run with --smoke on the CPU)")


class Block(nn.Module):
    """Pre-norm ViT block (attention through scaled_dot_product_attention: flash kernels on a GPU)."""

    def __init__(self, dim: int, heads: int, mlp: int) -> None:
        super().__init__()
        self.heads = heads
        self.n1, self.n2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.fc1, self.fc2 = nn.Linear(dim, mlp), nn.Linear(mlp, dim)

    def forward(self, x):
        b, n, c = x.shape
        q, k, v = self.qkv(self.n1(x)).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, c)
        x = x + self.proj(a)
        return x + self.fc2(F.gelu(self.fc1(self.n2(x))))


class DepthViT(nn.Module):
    """Patch-14 ViT + conv head -> (depth, mask) at 8/14 of the input size (the runner resizes them back)."""

    def __init__(self, dim: int, depth: int, heads: int, mlp: int, grid: tuple[int, int]) -> None:
        super().__init__()
        self.grid = grid
        self.embed = nn.Conv2d(3, dim, 14, 14)
        self.pos = nn.Parameter(torch.randn(1, grid[0] * grid[1], dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, heads, mlp) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.neck = nn.Sequential(
            nn.Conv2d(dim, 256, 1), nn.ConvTranspose2d(256, 128, 2, 2), nn.GELU(),
            nn.ConvTranspose2d(128, 64, 2, 2), nn.GELU(), nn.Conv2d(64, 64, 3, padding=1), nn.GELU(),
            nn.ConvTranspose2d(64, 32, 2, 2), nn.GELU(), nn.Conv2d(32, 2, 3, padding=1),
        )

    def forward(self, x):
        t = self.embed(x)
        b, c, h, w = t.shape
        t = t.flatten(2).transpose(1, 2) + self.pos
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t).transpose(1, 2).reshape(b, c, h, w)
        out = self.neck(t)  # (b, 2, 8h, 8w): depth logits and mask logits
        depth = 2.0 + 40.0 * torch.sigmoid(out[:, :1].float())
        mask = torch.sigmoid(out[:, 1:].float())
        return depth, mask


if smoke:  # tiny: 2 blocks of width 64 at 4 x 6 tokens
    cfg = dict(dim=64, depth=2, heads=4, mlp=128, grid=(4, 6))
else:  # ViT-L/14 at 45 x 80 = 3600 tokens (MoGe-2, resolution_level 9, 16:9)
    cfg = dict(dim=1024, depth=24, heads=16, mlp=4096, grid=(45, 80))
hw = (cfg["grid"][0] * 14, cfg["grid"][1] * 14)
path = work / ("tiny-vit.pt" if smoke else "vitl-3600.pt")
if not path.exists():
    t0 = time.perf_counter()
    torch.manual_seed(0)
    net = DepthViT(**cfg).eval()
    dtype = torch.float16 if device.startswith("cuda") else torch.float32
    net = net.to(device=device, dtype=dtype)
    n = sum(p.numel() for p in net.parameters())
    with torch.inference_mode():
        traced = torch.jit.trace(net, torch.rand(1, 3, *hw, device=device, dtype=dtype), check_trace=False)
    traced.save(str(path))
    try:  # the same network for the ONNX backend (section 5), where onnxruntime can run it on this device
        import warnings

        import onnxruntime

        if smoke or "CUDAExecutionProvider" in onnxruntime.get_available_providers():
            with warnings.catch_warnings(), torch.inference_mode():
                warnings.simplefilter("ignore")
                torch.onnx.export(net, (torch.rand(1, 3, *hw, device=device, dtype=dtype),), str(path.with_suffix(".onnx")),
                                  input_names=["image"], output_names=["depth", "mask"],
                                  dynamic_axes={"image": {0: "batch"}, "depth": {0: "batch"}, "mask": {0: "batch"}},
                                  opset_version=17, dynamo=False)
            print(f"{path.with_suffix('.onnx').name}: exported for the ONNX backend")
    except Exception as e:  # noqa: BLE001 - section 5 says it is skipped
        print(f"ONNX export skipped: {type(e).__name__}: {e}")
    tokens = cfg["grid"][0] * cfg["grid"][1]
    gflop = 2 * cfg["depth"] * (tokens * 12 * cfg["dim"] ** 2 + 2 * tokens**2 * cfg["dim"]) / 1e9
    print(f"{path.name}: {n / 1e6:.1f} M parameters, {tokens} tokens, input {hw[0]}x{hw[1]}, "
          f"~{gflop:.0f} GFLOP per image in the blocks, {dtype}; built in {time.perf_counter() - t0:.1f} s")
path.with_suffix(".toml").write_text(f"input_size = [{hw[0]}, {hw[1]}]\nmean = [0.485, 0.456, 0.406]\n"
                                     "std = [0.229, 0.224, 0.225]\n")

world = work / "world"
if not (world / "world" / "truth").is_dir():
    from labelgen.synthetic import generate_world

    size = dict(width=160, height=96, scenes=1, samples=2) if smoke else dict(width=1600, height=900, scenes=2, samples=4)
    t0 = time.perf_counter()
    info = generate_world(world, seed=0, inject=True, **size)
    print(f"demo world: {info.images} images of {size['width']}x{size['height']} in {time.perf_counter() - t0:.0f} s")
json.dump({"model": str(path)}, open(work / "gpu_check.json", "w"))
EOF
ROOT="$WORK/world/world"
if [ "$SMOKE" = 1 ]; then MODEL="$WORK/tiny-vit.pt"; SIDES="0,64"; else MODEL="$WORK/vitl-3600.pt"; SIDES="518,0"; fi
BENCH=(bench/pipeline.py --root "$ROOT" --model "$MODEL" --device "$DEVICE" --batch-size "$BATCH")

echo "== model-only vs full pipeline (ViT-L-sized network, labels at the first of $SIDES)"
for side in ${SIDES//,/ }; do
  run "$PY" "${BENCH[@]}" --repeat 2 --label-long-side "$side"
done

echo "== finish-pool scaling (full pipeline images/s, labels at 518 px long side)"
for threads in 1 2 4 8; do
  if [ "$SMOKE" = 1 ] && [ "$threads" -gt 2 ]; then break; fi
  echo "-- LABELGEN_FINISH_THREADS=$threads"
  LABELGEN_FINISH_THREADS=$threads run "$PY" "${BENCH[@]}" --repeat 1 --label-long-side "${SIDES%%,*}" | grep -E "^data|^\| (model only|pipeline)"
done

echo "== finish pool alone (label_image in k threads, no model or prepare thread; libraries one thread each)"
if [ "$SMOKE" = 1 ]; then COUNTS="1,2"; else COUNTS="1,2,4,8,16"; fi
run "$PY" "${BENCH[@]}" --finish-scaling "$COUNTS" --one-core --repeat 2 --label-long-side "$SIDES"

echo "== per-stage CPU (one core; the model row is the GPU network, timed in CPU time)"
run "$PY" "${BENCH[@]}" --stages-only --one-core --stage-repeat 2 --label-long-side "$SIDES"

echo "== ONNX backend: outputs resized on the device vs on the host (labels at ${SIDES%%,*})"
if [ -f "${MODEL%.pt}.onnx" ]; then
  ONNX_BENCH=(bench/pipeline.py --root "$ROOT" --model "onnx:${MODEL%.pt}.onnx" --device "$DEVICE" --batch-size "$BATCH")
  for where in device host; do
    echo "-- --resize-on $where"
    run "$PY" "${ONNX_BENCH[@]}" --repeat 2 --label-long-side "${SIDES%%,*}" --resize-on "$where"
  done
else
  echo "skipped: no ONNX export (onnxruntime without CUDAExecutionProvider, or the export failed: see above)"
fi

if [ -n "${MOGE:-}" ] && [ "$SMOKE" = 0 ]; then
  echo "== MoGe-2 checkpoint $MOGE (moge: backend), fp16"
  run "$PY" bench/pipeline.py --root "$ROOT" --model "moge:$MOGE" --device "$DEVICE" --fp16 --batch-size "$BATCH" \
    --repeat 2 --label-long-side 518
fi
echo "== done"
