#!/usr/bin/env bash
# The real-data quality numbers end to end, as docs/benchmarks.md reports them.
#
#     bash benchmarks/quality.sh [OUT_DIR=runs/quality] [MINUTES=20] [SEED=0]
#
# Splits of ../shared/data/human (dataset-2 takes by their number):
#   human-db  the dataset-1 clips: the bundle's human database
#   dev       dataset-2 clips whose take number is 1 mod 4: the checkpoint is chosen on these
#   eval      the other dataset-2 clips: never trained on, never in a database, never chosen on
# The training reads the dog and human-db + dev; every other epoch's checkpoint is built with
# build's defaults and evaluated on dev; the one benchmarks/select_training.py ranks first is
# evaluated on eval, with the paper's tables.  About MINUTES of training, then 4 min per
# kept checkpoint and 5 min for the held-out evaluation, on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/quality}
MINUTES=${2:-20}
SEED=${3:-0}
SHARED=$(realpath ../shared/data)
mkdir -p "$OUT/human-db" "$OUT/dev" "$OUT/eval" "$OUT/human-train"
for clip in "$SHARED"/human/*.bvh; do
    name=$(basename "$clip")
    case "$name" in
        dataset-1_*) split=human-db ;;
        dataset-2_*) take=${name##*_}; take=$((10#${take%.bvh}))
                     if (( take % 4 == 1 )); then split=dev; else split=eval; fi ;;
        *) continue ;;
    esac
    ln -sf "$clip" "$OUT/$split/$name"
    [ "$split" = eval ] || ln -sf "$clip" "$OUT/human-train/$name"
done
[ -f "$OUT/model.pt" ] || python3 benchmarks/bench_train.py real --minutes "$MINUTES" \
    --seed "$SEED" --keep-every 2 --human "$OUT/human-train" --out "$OUT/model.pt"
# The last checkpoint, unless it is also kept as its epoch's (the same weights).
last=$(python3 -c "import json, sys; print(json.load(open(sys.argv[1]))[-1]['epoch'])" \
    "$OUT/model.log.json")
final="$OUT/model.pt"
[ -f "$(printf '%s/model.epoch%03d.pt' "$OUT" "$last")" ] && final=
for ckpt in "$OUT"/model.epoch*.pt $final; do
    name=$(basename "$ckpt" .pt)
    [ -f "$OUT/dev-$name.json" ] && continue
    phasematch build --model "$ckpt" --character dog="$SHARED/dog" \
        --character human="$OUT/human-db" --out "$OUT/bundle-$name" --quiet
    phasematch evaluate "$OUT/bundle-$name" --queries "$OUT/dev" --no-unscaled --online \
        --no-tables --no-progress --json "$OUT/dev-$name.json" > /dev/null
done
python3 benchmarks/select_training.py "$OUT"/dev-*.json | tee "$OUT/select.md"
first=$(sed -n 's/^first: .*dev-\(.*\)\.json$/\1/p' "$OUT/select.md")
for bundle in "$OUT"/bundle-*; do  # 850 MB each: keep the chosen one only
    [ "$bundle" = "$OUT/bundle-$first" ] || rm -rf "$bundle"
done
phasematch evaluate "$OUT/bundle-$first" --queries "$OUT/eval" --no-unscaled --online \
    --no-progress --json "$OUT/eval.json" | tee "$OUT/eval.md"
