#!/usr/bin/env bash
# The evidence sweep, one ladder cell at a time, each committed-ready as it lands:
#   scripts/ladder_cells.sh RECIPE OUT RESULTS_DIR VARIANT:SEED [VARIANT:SEED ...]
# e.g. scripts/ladder_cells.sh occluded_crossing runs/ladder-v1-oc /tmp/ladder-v1-oc compact:0 naive:0 lstm:0 compact:1
# Run it from a git worktree at a fixed commit (editing the package must not change a running sweep). Every cell
# is the recipe's BC + DAgger (`ppo.frames=0`: the ladder compares variants after imitation, as the paper's
# ablations do) with only the variant and the training seed changing, evaluated on the 500 report seeds
# 300000-300499 beside rule-history and rule-memoryless. After each cell, RESULTS_DIR gets ladder.json and
# every finished cell gzipped (cells/*.json.gz, with the commit in COMMIT): copy it to docs/results/<ladder>/ and
# commit, so a restart loses at most the cell in progress (`--resume` continues the ladder in OUT).
# `compact-agent bench ladder RECIPE --resume --no-train --out OUT` then prints every table of the finished cells.
set -euo pipefail
recipe=$1; out=$2; results=$3; shift 3
commit=$(git rev-parse HEAD)
mkdir -p "$results/cells"
for cell in "$@"; do
  variant=${cell%%:*}; seed=${cell##*:}
  if [ -f "$results/cells/$variant-s$seed.json.gz" ]; then echo "[ladder] $cell: done already"; continue; fi
  resume=(); [ -f "$out/ladder.json" ] && resume=(--resume)
  echo "[ladder] $cell: training in $out ($(date -u +%H:%M))"
  .venv/bin/compact-agent bench ladder "$recipe" --variants "$variant" --train-seeds "$seed" --episodes 500 \
    --seed 300000 --batch 32 --baselines rule-history rule-memoryless --set ppo.frames=0 --set threads=1 \
    --out "$out" --no-progress "${resume[@]}" > /dev/null
  cp "$out/ladder.json" "$results/"
  for f in "$out"/cells/*.json; do
    [ -f "$results/cells/$(basename "$f").gz" ] || gzip -c "$f" > "$results/cells/$(basename "$f").gz"
  done
  echo "$commit" > "$results/COMMIT"
  echo "[ladder] $cell: finished ($(date -u +%H:%M))"
done
