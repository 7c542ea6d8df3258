#!/usr/bin/env bash
# The real-data numbers end to end: train on ../shared/data (dog + all human clips) within a
# time budget, build a bundle whose human database holds the dataset-1 clips only, then
# evaluate with held-apart dataset-2 clips as queries (walk and run takes).
#
#     bash benchmarks/quality.sh [OUT_DIR=runs/quality] [MINUTES=25] [QUERY_CLIPS=80] [LAMBDA_SPEED=90]
#
# LAMBDA_SPEED 0 with --max-pose-cost none is the paper's cost; build's defaults (90, and the pose bound 2)
# were chosen on a development split (docs/benchmarks.md).
# About 25 min of training, 1-2 min of build and 7 min of evaluation on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/quality}
MINUTES=${2:-25}
CLIPS=${3:-80}
SPEED=${4:-90}
SHARED=$(realpath ../shared/data)
mkdir -p "$OUT/human-db" "$OUT/human-q"
ln -sf "$SHARED"/human/dataset-1_*.bvh "$OUT/human-db/"
ln -sf "$SHARED"/human/dataset-2_*.bvh "$OUT/human-q/"
[ -f "$OUT/model.pt" ] || python3 benchmarks/bench_train.py real --minutes "$MINUTES" --out "$OUT/model.pt"
phasematch build --model "$OUT/model.pt" --character dog="$SHARED/dog" \
    --character human="$OUT/human-db" --out "$OUT/bundle" --lambda-speed "$SPEED" --quiet
phasematch evaluate "$OUT/bundle" --queries "$OUT/human-q" --max-clips "$CLIPS" \
    --json "$OUT/eval.json" --no-progress | tee "$OUT/eval.md"
phasematch plot "$OUT/bundle" --out "$OUT/plots"
