#!/usr/bin/env bash
# How docs/results was produced for this landing: grid by grid, policy group by policy group, merged into
# each grid's results.json (--merge), then the communication analysis and one re-assembly of RESULTS.md.
# One command does everything sequentially instead: python -m dmca.evaluation.reproduce --out docs/results
# KEEP_BASELINES=1 re-runs only the learned DMCA models and keeps the orca, bvc and ga3c rows already there
# (they do not change when only dmca / dmca-lc are retrained).
set -euo pipefail
cd "$(dirname "$0")/.."
py=.venv/bin/python
out=${1:-docs/results}
export OMP_NUM_THREADS=1
all=circle_r0.5,swap,circle_r0.2,obstacle_swap,group_swap,selcomm_random,formation,random
base=",orca,bvc"
[ "${KEEP_BASELINES:-0}" = 1 ] && base=""
$py -m dmca.evaluation.reproduce --out "$out" --grids circle_r0.5,swap --no-comm --merge \
  --policies "dmca$base,dmca+none,dmca+broadcast,dmca+distance:6"
$py -m dmca.evaluation.reproduce --out "$out" --no-comm --merge --policies "dmca$base" \
  --grids circle_r0.2,obstacle_swap,group_swap,selcomm_random,formation,random
[ -n "$base" ] && $py -m dmca.evaluation.reproduce --out "$out" --grids "$all" --no-comm --merge --policies ga3c
$py -m dmca.evaluation.reproduce --out "$out" --grids "$all" --no-comm --merge --policies dmca-lc
$py -m dmca.evaluation.reproduce --out "$out" --grids none --models dmca,dmca-lc,ga3c
echo "done: $out/RESULTS.md"
