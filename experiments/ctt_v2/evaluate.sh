#!/usr/bin/env bash
# CTT v2 (issue 23): the held-out evaluation of a checkpoint, every held-out set with the
# joint scorer's ranking and the marginal ranking, one JSON file each in eval/, then the
# summary table (summarize.py).
#
#   bash experiments/ctt_v2/evaluate.sh [CKPT] [BASELINE_CKPT]
#
# CKPT defaults to runs/ctt_v2/ckpt_last.pt, BASELINE_CKPT (the no-mode model that
# eval-ctt reports as baselines.no_mode_latent) to runs/nomode_v2/ckpt_last.pt when present.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/ctt_v2
CKPT=${1:-runs/ctt_v2/ckpt_last.pt}
BASE=${2:-runs/nomode_v2/ckpt_last.pt}
BASE_ARGS=()
[[ -f $BASE ]] && BASE_ARGS=(--baseline-ckpt "$BASE")
mkdir -p $HERE/eval
for set in highway highway_congested merge roundabout intersection ngsim; do
  dir=data/val/$set
  [[ $set == ngsim ]] && dir=data/ngsim/val
  for rank in scorer marginal; do
    out=$HERE/eval/${set}_${rank}.json
    .venv/bin/ctt-rl eval-ctt --ckpt "$CKPT" --data "$dir" --json --modes 6 --threads 1 \
      --quiet --ranking $rank "${BASE_ARGS[@]}" > "$out.tmp"
    mv "$out.tmp" "$out"
  done
done
.venv/bin/python $HERE/summarize.py $HERE/eval
