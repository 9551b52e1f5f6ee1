#!/usr/bin/env bash
# The paper's experiment's tables, plots and training curves, from its workdirs into
# results/lighthouse (after `python -m jaxkart.experiment configs/lighthouse/paper.py`); its
# evaluation's tables and plots into results/lighthouse/paper (results/lighthouse/summary.json
# is the closed-loop experiment's final evaluation, docs/closed_loop.md):
#
#   bash scripts/paper_results.sh
#   JAXKART_PY=echo bash scripts/paper_results.sh   # print the commands, touch nothing
#
# JAXKART_PAPER_RUNS (runs/paper) holds the workdirs, as for the experiment.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${JAXKART_PY:-.venv/bin/python}"
R="${JAXKART_PAPER_RUNS:-runs/paper}"
PAPER=data/lighthouse_paper
NODRIFT=data/lighthouse_nodrift
RESULTS=results/lighthouse

x() { if [ "$PY" = echo ]; then echo "$*"; else "$@"; fi; }
x mkdir -p "$RESULTS/videos" "$RESULTS/paper"
x cp "$R/eval/results.md" "$R/eval/runs.csv" "$R/eval/summary.json" "$R/eval/"*.png "$RESULTS/paper/"
x cp "$R/eval/videos/DriftModel.mp4" "$R/eval/videos/DriftModel_k60.mp4" \
  "$R/eval/videos/DriftModel_k60_e2e_mix.mp4" "$R/eval/videos/DriftModel_k60_e2e_drifton.mp4" \
  "$R/eval/videos/coach.mp4" "$R/eval/videos/coach_drift.mp4" "$RESULTS/videos/" \
  || true
for run in ae_rgb ae_gray planner planner_steer planner_gray planner_steer_gray nodrift drift \
    full drift_long full_long drift_xl drift_k60 drift_k60_xl drift_k60_s1 \
    drift_k60_rtg10 drift_k60_top10 drift_k60_mix drift_k60_e2e drift_k60_e2e_mix \
    drift_k60_e2e_mix10 drift_k60_e2e_drifton drift_k60_e2e_drifton_s1 \
    drift_k60_e2e_nodriftin drift_k60_ft bc bc_top25; do
  if [ -f "$R/$run/learning_curves.png" ]; then
    x cp "$R/$run/learning_curves.png" "$RESULTS/curves_$run.png"
    x cp "$R/$run/config.json" "$RESULTS/config_$run.json"
  fi
done
if [ "$PY" = echo ]; then
  echo "-m jaxkart.dataset_stats $PAPER $NODRIFT > $RESULTS/datasets.md"
else
  $PY -m jaxkart.dataset_stats "$PAPER" "$NODRIFT" > "$RESULTS/datasets.md.tmp"
  mv "$RESULTS/datasets.md.tmp" "$RESULTS/datasets.md"
fi
# the paper's figure: its controllers and the best DTs of each session
$PY scripts/plot_controllers.py "$R/eval/summary.json" --out "$RESULTS/paper/median_steps_key.png" \
  --controllers "coach,coach_drift,ai,planner_steer,NoDriftModel,DriftModel,FullModel,BC,\
BC_top25,DriftModel_k60,DriftModel_k60_e2e_mix,DriftModel_k60_e2e_drifton,\
DriftModel_k60_e2e_drifton_s1"
# the drift output against the coach's, offline (~2 min each; kept once written)
for run in drift_k60_e2e_mix drift_k60_e2e_drifton; do
  out="$RESULTS/drift_calibration_${run#drift_k60_}.md"
  [ -f "$out" ] || $PY scripts/drift_calibration.py "$R/$run" --out "$out"
done
echo "results: $RESULTS"
