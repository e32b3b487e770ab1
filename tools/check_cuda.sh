#!/usr/bin/env bash
# The CUDA path in one short run, for a machine with an NVIDIA GPU (about 5 minutes on an H100):
#   tools/check_cuda.sh            # after ./setup.sh; prints every figure, writes out/cuda_check/
# 1. env speed on the GPU, 2. PPO end to end at 65,536 envs (the 1,000,000 SPS goal), 3. a short
# training run with checkpoint, then its evaluation, all with --device cuda.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
OUT=${OUT:-out}/cuda_check
rm -rf "$OUT" && mkdir -p "$OUT"
$PY -c "import torch, taichi as ti; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')"
$PY tools/bench_env.py --device cuda --envs 4096 65536 262144 --reference-envs 16 --seconds 2 2>&1 | tee "$OUT/bench_env.txt"
$PY tools/bench_ppo.py --device cuda --num-envs 65536 --iterations 4 2>&1 | tee "$OUT/bench_ppo.txt"
$PY tools/bench_ppo.py --device cuda --num-envs 4096 --iterations 4 2>&1 | tee -a "$OUT/bench_ppo.txt"
$PY agents/ppo_taichi.py --device cuda --city cities/curriculum/01_1_building.json --num-envs 16384 \
    --total-timesteps 3000000 --runs-dir "$OUT/runs" --no-progress --exp-name cuda_check > "$OUT/train.txt" 2>&1 \
    || { tail -30 "$OUT/train.txt"; exit 1; }
tail -3 "$OUT/train.txt"
$PY agents/ppo_taichi.py --device cuda --eval --checkpoint "$(ls "$OUT"/runs/*/checkpoint.pt | head -1)" \
    --city cities/curriculum/01_1_building.json --episodes 10 --no-export --out "$OUT/eval" 2>&1 | tee "$OUT/eval.txt" | tail -5
