#!/usr/bin/env bash
# Issue 24's benchmarks on a GPU, in under 5 minutes (run from the repository root on a
# machine with jax[cuda]): the dense kernel and the transposed index at 1.3x10^6 references
# in the places and random regimes (experiments/search_regimes.py), then the small-map
# recording when it is there. Results go to $OUT (default experiments/results/device/).
# The host-ranked paths (transposed-qb1, pruned) are CPU designs: on a GPU the transposed
# index ranks on the device and the pruned index falls back to it, so they are left out.
set -euo pipefail
OUT=${OUT:-experiments/results/device}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv > "$OUT/gpu.txt" 2>&1 || true
export PYTHONPATH=${PYTHONPATH:-$PWD}
timeout 200 python experiments/search_regimes.py --refs "${REFS:-1300000}" --queries 512 \
    --repeats 2 --batches 1,64 --paths dense,transposed --out "$OUT/search_regimes" \
    2>&1 | tail -30
CLIP=${CLIP:-/work/shared/data/davis346_road.aedat4}
if [ -f "$CLIP" ]; then
    timeout 80 python experiments/online_latency.py --clip "$CLIP" --repeats 1 \
        --out "$OUT/online_latency" 2>&1 | tail -12
fi
