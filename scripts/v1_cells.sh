#!/usr/bin/env bash
# Train v1 recipe cells one after another, resumably: scripts/v1_cells.sh RESULTS_DIR RECIPE:SEED [RECIPE:SEED ...]
# Run it from a git worktree at a fixed commit (so editing the package does not change a running sweep); each
# cell trains in runs/v1/RECIPE-sSEED (resumed if it exists) on one dataset per recipe (runs/v1/data), and when
# it finishes its small result files (recipe, summary with per-phase CPU time, eval, per-policy evaluations
# gzipped, the commit, and the selected weights under weights/) are copied to RESULTS_DIR/RECIPE/sSEED; commit
# the small files to docs/results/v1 and ship the weights with scripts/ship_pretrained.py (not into docs/results).
set -euo pipefail
results=$1; shift
commit=$(git rev-parse HEAD)
for cell in "$@"; do
  recipe=${cell%%:*}; seed=${cell##*:}
  out=runs/v1/$recipe-s$seed
  dest=$results/$recipe/s$seed
  [ -f "$dest/summary.json" ] && { echo "[v1] $cell: done already"; continue; }
  resume=(); [ -d "$out" ] && resume=(--resume)
  echo "[v1] $cell: training in $out ($(date -u +%H:%M))"
  .venv/bin/compact-agent train "$recipe" --out "$out" --set seed="$seed" --set dataset.root=runs/v1/data \
    --no-progress "${resume[@]}"
  mkdir -p "$dest"
  cp "$out/recipe.json" "$out/summary.json" "$out/eval.json" "$dest/"
  for f in "$out"/eval/*/*.json; do gzip -c "$f" > "$dest/$(basename "$f").gz"; done
  echo "$commit" > "$dest/COMMIT"
  # The selected weights too (config + safetensors + checksums, < 1 MB each): a run directory lives outside git,
  # and a cell whose weights are lost cannot be shipped: `scripts/ship_pretrained.py --run DEST` ships them from here.
  for tag in ppo-best final; do
    if [ -d "$out/checkpoints/$tag" ]; then
      mkdir -p "$dest/weights/$tag"
      cp "$out/checkpoints/$tag"/{config.json,model.safetensors,checksums.json,metadata.json} "$dest/weights/$tag/"
    fi
  done
  echo "[v1] $cell: finished ($(date -u +%H:%M))"
done
