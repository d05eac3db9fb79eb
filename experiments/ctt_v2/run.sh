#!/usr/bin/env bash
# CTT v2 (issue 23): the data, then training of the lean network, resumable across
# machines. Every step is idempotent: generation and import resume their datasets (they
# are seeded, so a fresh machine rebuilds the same windows), and training resumes
# runs/ctt_v2 from its last checkpoint, or from the one committed here when runs/ is gone.
#
#   bash experiments/ctt_v2/run.sh [ctt|nomode] [STOP_AFTER_STEPS]
#
# `nomode` trains the no-mode baseline (issue 23 item 6): the same network, data and
# steps with the latent modes learned only through the min-over-K loss
# (--no-mode-supervision), in runs/nomode_v2. Both runs can go at once, one core each.
# Afterwards `bash experiments/ctt_v2/run.sh save` copies each run's last checkpoint and
# log here (ckpt_last.pt / log.jsonl, nomode/...), to be committed.
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/ctt_v2
BIN=.venv/bin
if [[ "${1:-}" == "save" ]]; then
  for pair in "runs/ctt_v2:$HERE" "runs/nomode_v2:$HERE/nomode"; do
    run=${pair%%:*} dest=${pair#*:}
    if [[ -f $run/ckpt_last.pt ]]; then
      mkdir -p "$dest" && cp "$run/ckpt_last.pt" "$run/log.jsonl" "$dest/"
    fi
  done
  exit 0
fi
KIND=ctt
if [[ "${1:-}" == "ctt" || "${1:-}" == "nomode" ]]; then KIND=$1; shift; fi
RUN=runs/ctt_v2 SAVED=$HERE EXTRA=()
if [[ $KIND == nomode ]]; then
  RUN=runs/nomode_v2 SAVED=$HERE/nomode EXTRA=(--no-mode-supervision --num-modes 6)
fi
STOP=()
[[ -n "${1:-}" ]] && STOP=(--stop-after "$1")

G="$BIN/ctt-rl generate --stride 1.0 --workers 2 --quiet"
for s in highway merge roundabout intersection; do
  $G --scenario $s --episodes 10 --seed 1000 --out data/val/$s
done
$G --scenario highway --episodes 10 --seed 1000 --out data/val/highway_congested --traffic-preset congested
G="$BIN/ctt-rl generate --seed 0 --stride 0.5 --episodes-per-shard 10 --workers 2 --quiet"
$G --scenario highway --episodes 100 --out data/train/highway
$G --scenario highway --episodes 40 --out data/train/highway_congested --traffic-preset congested
$G --scenario merge --episodes 60 --out data/train/merge
$G --scenario roundabout --episodes 60 --out data/train/roundabout
$G --scenario intersection --episodes 40 --out data/train/intersection
$BIN/ctt-rl import-ngsim ../shared/data/commonroad --out data/ngsim --stride 0.5 --egos-per-time 4 --quiet

# NGSIM's 876 training windows count four times (3 504 of 21 953 windows: 16 %)
NG=data/ngsim/train
ARGS=(
  --data data/train/highway data/train/highway_congested data/train/merge
         data/train/roundabout data/train/intersection $NG $NG $NG $NG
  --val data/val/highway data/val/highway_congested data/val/merge data/val/roundabout
        data/val/intersection data/ngsim/val
  --out $RUN --steps 12000 --batch-size 16 --lr 1e-3 --warmup 200
  --eval-every 500 --ckpt-every 250 --val-batches 16 --val-modes 6 --threads 1 --seed 0 --quiet
  --d-model 32 --d-edge 16 --enc-blocks 1 --refine-rounds 1 --no-a2l-history "${EXTRA[@]}"
)
if [[ ! -f $RUN/ckpt_last.pt && -f $SAVED/ckpt_last.pt ]]; then
  mkdir -p $RUN && cp $SAVED/ckpt_last.pt $SAVED/log.jsonl $RUN/
fi
if [[ -f $RUN/ckpt_last.pt ]]; then
  $BIN/ctt-rl train-ctt "${ARGS[@]}" --resume "${STOP[@]}"
else
  $BIN/ctt-rl train-ctt "${ARGS[@]}" "${STOP[@]}"
fi
