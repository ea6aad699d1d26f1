#!/usr/bin/env bash
# Export the best checkpoints of the training runs to models/, keep their logs, and plot the training curves.
# Usage: scripts/ship_models.sh [RUNS_DIR]   (default runs/)
# Each entry is RUN:MODEL[:CHECKPOINT]: the run directory under RUNS_DIR, the name it ships as in models/, and
# the checkpoint exported (default RUN/best.pt; e.g. the one scripts/select_checkpoint.py chose).
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-runs}
py=.venv/bin/python
mkdir -p models/checkpoints docs/results/training
for entry in ${SHIP:-dmca-s7c:dmca:models/checkpoints/dmca.shipped.pt dmca-lc-s6b:dmca-lc:models/checkpoints/dmca-lc.shipped.pt ga3c:ga3c}; do
  IFS=: read -r run name ckpt <<< "$entry"
  ckpt=${ckpt:-$runs/$run/best.pt}
  [ -f "$ckpt" ] || { echo "skip $name: no $ckpt"; continue; }
  $py -m dmca.deploy.cli export --checkpoint "$ckpt" --out models --name "$name"
  cp "$runs/$run/log.csv" "docs/results/training/$name.log.csv"
  cp "$runs/$run/train.log" "docs/results/training/$name.train.log"
  cp "$runs/$run/config.json" "docs/results/training/$name.config.json"
  # resumable in a later session: cp models/checkpoints/NAME.last.pt runs/RUN/last.pt; dmca train --resume
  cp "$runs/$run/last.pt" "models/checkpoints/$name.last.pt"
done
$py - <<'PY'
from pathlib import Path
from dmca.evaluation.plots import plot_training_log
# The shipped models' own runs only: with every side run's log beside them the legend buries the plot.
shipped = [p.stem for p in sorted(Path("models").glob("*.json")) if p.stem != "untrained"]
logs = {name: Path(f"docs/results/training/{name}.log.csv") for name in shipped}
plot_training_log({k: v for k, v in logs.items() if v.is_file()}, "docs/results/training/curves.png")
PY
