#!/usr/bin/env bash
# Export the best checkpoints of the training runs to models/, keep their logs, and plot the training curves.
# Usage: scripts/ship_models.sh [RUNS_DIR]   (default runs/)
# Each entry is RUN:MODEL: the run directory under RUNS_DIR and the name it ships as in models/.
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-runs}
py=.venv/bin/python
mkdir -p models/checkpoints docs/results/training
for entry in ${SHIP:-dmca-s2:dmca dmca-lc-s2:dmca-lc ga3c:ga3c}; do
  run=${entry%%:*} name=${entry##*:}
  [ -f "$runs/$run/best.pt" ] || { echo "skip $name: no $runs/$run/best.pt"; continue; }
  $py -m dmca.deploy.cli export --checkpoint "$runs/$run/best.pt" --out models --name "$name"
  cp "$runs/$run/log.csv" "docs/results/training/$name.log.csv"
  cp "$runs/$run/train.log" "docs/results/training/$name.train.log"
  cp "$runs/$run/config.json" "docs/results/training/$name.config.json"
  # resumable in a later session: cp models/checkpoints/NAME.last.pt runs/RUN/last.pt; dmca train --resume
  cp "$runs/$run/last.pt" "models/checkpoints/$name.last.pt"
done
$py - <<'PY'
from pathlib import Path
from dmca.evaluation.plots import plot_training_log
logs = {p.name.split(".")[0]: p for p in sorted(Path("docs/results/training").glob("*.log.csv"))}
plot_training_log(logs, "docs/results/training/curves.png")
PY
