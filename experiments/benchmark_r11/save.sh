#!/usr/bin/env bash
# Copy the small files of every finished run of runs/bench_r11 here, to be committed: a
# training run's run.json, eval.jsonl and held-out evaluations once run.json exists (an
# unfinished run is left out: its checkpoint is in runs/), every rule baseline's
# evaluation, and the settings.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=runs/bench_r11 HERE=experiments/benchmark_r11
cp $OUT/settings.json $HERE/
{
  find $OUT/runs -name run.json | while read -r f; do ls "${f%/*}"/run.json "${f%/*}"/eval*.json*; done
  find $OUT/runs -maxdepth 3 -name 'eval_*.json'
} | sort -u | while read -r f; do
  d="$HERE/${f#"$OUT"/}"
  mkdir -p "${d%/*}" && cp "$f" "$d"
done
