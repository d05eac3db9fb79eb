#!/usr/bin/env bash
# The revision-11 full-budget runs, one after another (each takes both cores), breadth
# first over scenarios so that every scenario has a seed early. Each finished run's small
# files are copied to experiments/benchmark_r11/runs (checkpoints stay in runs/).
#
#   bash experiments/benchmark_r11/queue.sh PLANNER SEEDS SCENARIO...
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT=runs/bench_r11
planner=$1 seeds=$2; shift 2
mkdir -p $OUT
[[ -f $OUT/settings.json ]] || cp experiments/benchmark_r11/settings.json $OUT/ 2>/dev/null || true
[[ -d experiments/benchmark_r11/runs ]] && cp -rn experiments/benchmark_r11/runs $OUT/
for s in $(seq 1 "$seeds"); do
  for sc in "$@"; do
    .venv/bin/ctt-rl benchmark --out $OUT --scenarios "$sc" --planners "$planner" --seeds "$s" \
      --env start_bank=2048 --no-gifs --json > "$OUT/${sc}_${planner}_${s}.out" 2> "$OUT/${sc}_${planner}_${s}.err"
    echo "$(date -u +%H:%M) $sc $planner seeds=$s rc=$?" >> $OUT/queue.log
    bash experiments/benchmark_r11/save.sh
  done
done
