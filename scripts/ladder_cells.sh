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
# LADDER_SETS="KEY=VALUE ..." adds recipe overrides to every cell; give such a row its own OUT and RESULTS_DIR, e.g.
# the paper's loss exactly (no reconstruction head, no codebook restarts, no BC weighting):
#   LADDER_SETS="model.lambda_post_rec=0 model.codebook_restart=0 bc.action_weight=0 bc.change_weight=0" \
#     scripts/ladder_cells.sh occluded_crossing runs/ladder-v1-oc-paperloss /tmp/ladder-v1-oc-paperloss compact:0
set -euo pipefail
recipe=$1; out=$2; results=$3; shift 3
extra=(); for kv in ${LADDER_SETS:-}; do extra+=(--set "$kv"); done
commit=$(git rev-parse HEAD)
mkdir -p "$results/cells"
for cell in "$@"; do
  variant=${cell%%:*}; seed=${cell##*:}
  if [ -f "$results/cells/$variant-s$seed.json.gz" ]; then echo "[ladder] $cell: done already"; continue; fi
  resume=(); [ -f "$out/ladder.json" ] && resume=(--resume)
  echo "[ladder] $cell: training in $out ($(date -u +%H:%M))"
  .venv/bin/compact-agent bench ladder "$recipe" --variants "$variant" --train-seeds "$seed" --episodes 500 \
    --seed 300000 --batch 32 --baselines rule-history rule-memoryless --set ppo.frames=0 --set threads=1 "${extra[@]}" \
    --out "$out" --no-progress "${resume[@]}" > /dev/null
  cp "$out/ladder.json" "$results/"
  for f in "$out"/cells/*.json; do
    [ -f "$results/cells/$(basename "$f").gz" ] || gzip -c "$f" > "$results/cells/$(basename "$f").gz"
  done
  echo "$commit" > "$results/COMMIT"
  echo "[ladder] $cell: finished ($(date -u +%H:%M))"
done
