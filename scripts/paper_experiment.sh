#!/usr/bin/env bash
# The paper's experiment on lighthouse, sized for a 2-core CPU. Every stage resumes where it
# stopped (collection, training and evaluation all do): rerun the same command after a kill.
#
#   bash scripts/paper_experiment.sh                 # every stage, in order
#   bash scripts/paper_experiment.sh full bc eval    # only these stages
#
# Stages: collect ae ae_gray planner planner_steer planner_gray planner_steer_gray nodrift drift
# full drift_long full_long drift_xl drift_k60 drift_k60_xl drift_k60_s1 drift_k60_rtg10
# drift_k60_top10 drift_k60_mix drift_k60_e2e drift_k60_e2e_mix drift_k60_e2e_mix10
# drift_k60_e2e_drifton drift_k60_e2e_drifton_s1 drift_k60_e2e_nodriftin drift_k60_ft bc bc_top
# eval results.
# Sizes (environment): JAXKART_AE_STEPS (2000), JAXKART_PLANNER_STEPS (1500),
# JAXKART_PLANNER_STEER_STEPS (750),
# JAXKART_DT_STEPS (800), JAXKART_DT_LONG_STEPS (3000: the *_long stages), JAXKART_DT_XL_STEPS
# (8000: drift_xl, drift_k60_xl), JAXKART_DT_FT_STEPS (1500: drift_k60_ft), JAXKART_DT_E2E_STEPS
# (800: drift_k60_e2e, _e2e_mix, _e2e_nodriftin), JAXKART_DT_E2E_LONG_STEPS (1200: _e2e_mix10),
# JAXKART_DT_DRIFTON_STEPS (600: drift_k60_e2e_drifton, _s1), JAXKART_EVAL_RUNS (20);
# JAXKART_PAPER_RUNS (runs/paper) holds the workdirs, results/lighthouse the tables and plots.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${JAXKART_PY:-.venv/bin/python}"  # JAXKART_PY=echo prints the commands, runs nothing
R="${JAXKART_PAPER_RUNS:-runs/paper}"
PAPER=data/lighthouse_paper
NODRIFT=data/lighthouse_nodrift
AE_STEPS="${JAXKART_AE_STEPS:-2000}"
PLANNER_STEPS="${JAXKART_PLANNER_STEPS:-1500}"
PLANNER_STEER_STEPS="${JAXKART_PLANNER_STEER_STEPS:-750}"
DT_STEPS="${JAXKART_DT_STEPS:-800}"
DT_LONG_STEPS="${JAXKART_DT_LONG_STEPS:-3000}"
DT_XL_STEPS="${JAXKART_DT_XL_STEPS:-8000}"
RUNS="${JAXKART_EVAL_RUNS:-20}"
RESULTS=results/lighthouse

# The image encoder of every Decision Transformer (and BC): the steer-weighted planner's (trained
# on the exact aim points of the collected frames, from the autoencoder's), frozen. JAXKART_DT_ENCODER=$R/ae_rgb
# gives the paper's autoencoder encoder instead (frozen, it did not drive: see the README).
ENCODER="${JAXKART_DT_ENCODER:-$R/planner_steer}"
# Every Decision Transformer: the encoder frozen (embeddings computed once, shared by the runs),
# K=20 step windows (the original DT's), 32 windows per step; best checkpoint by validation loss.
DT=(--config.model.frozen_encoder=True --config.data.window=sliding
    --config.model.context_length=20 --config.data.batch_size=32
    --config.optim.learning_rate=3e-4 --config.optim.warmup_steps=100
    --config.optim.schedule=cosine --config.optim.end_learning_rate_fraction=0.1
    --config.train.steps="$DT_STEPS" --config.train.eval_every=200
    --config.train.checkpoint_every=200 --config.train.max_eval_batches=40
    --config.train.progress_bar=False --config.embedding_cache="$R/embeddings")

stage_collect() {
  $PY collect.py --config configs/collect_paper.py
  $PY collect.py --config configs/collect_nodrift.py
  # Episodes collected before the progress cap (env.py) get it now; a no-op otherwise.
  $PY collect.py --repair_rewards "$PAPER"
  $PY collect.py --repair_rewards "$NODRIFT"
}

ae() {  # ae WORKDIR [overrides...]
  local workdir="$1"; shift
  $PY train.py --config configs/autoencoder.py --workdir "$workdir" --config.data.store="$PAPER" \
    --config.train.steps="$AE_STEPS" --config.train.eval_every=500 \
    --config.train.checkpoint_every=250 --config.train.max_eval_batches=50 \
    --config.train.progress_bar=False "$@"
}
stage_ae() { ae "$R/ae_rgb"; }
stage_ae_gray() { ae "$R/ae_gray" --config.model.grayscale=True; }

PLANNER=(--config.data.store="$PAPER" --config.optim.warmup_steps=100
         --config.train.eval_every=250 --config.train.checkpoint_every=250
         --config.train.max_eval_batches=50 --config.train.progress_bar=False)
stage_planner() {  # aim-point MSE only, from the autoencoder's encoder
  $PY train.py --config configs/planner.py --workdir "$R/planner" "${PLANNER[@]}" \
    --config.init_encoder_from="$R/ae_rgb" --config.train.steps="$PLANNER_STEPS" \
    --config.loss.planner_steer_speed=0
}
stage_planner_steer() {  # ... then trained on with the coach's steer at 15 m/s in the loss
  $PY train.py --config configs/planner.py --workdir "$R/planner_steer" "${PLANNER[@]}" \
    --config.init_from="$R/planner" --config.train.steps="$PLANNER_STEER_STEPS" \
    --config.loss.planner_steer_speed=15
}
# The same two planner stages from the grayscale autoencoder: which autoencoder controls better.
stage_planner_gray() {
  $PY train.py --config configs/planner.py --workdir "$R/planner_gray" "${PLANNER[@]}" \
    --config.model.grayscale=True --config.init_encoder_from="$R/ae_gray" \
    --config.train.steps="$PLANNER_STEPS" --config.loss.planner_steer_speed=0
}
stage_planner_steer_gray() {
  $PY train.py --config configs/planner.py --workdir "$R/planner_steer_gray" "${PLANNER[@]}" \
    --config.model.grayscale=True --config.init_from="$R/planner_gray" \
    --config.train.steps="$PLANNER_STEER_STEPS" --config.loss.planner_steer_speed=15
}

stage_nodrift() {  # steer only, on the no-drift set
  $PY train.py --config configs/nodrift.py --workdir "$R/nodrift" --config.data.store="$NODRIFT" \
    --config.init_encoder_from="$ENCODER" "${DT[@]}"
}
drift() {  # drift WORKDIR INIT [overrides...]: a DriftModel on all data, from INIT's best
  local workdir="$1" init="$2"; shift 2
  $PY train.py --config configs/drift.py --workdir "$R/$workdir" \
    --config.data.store="$PAPER,$NODRIFT" --config.init_from="$R/$init" "${DT[@]}" "$@"
}
stage_drift() { drift drift nodrift; }  # NoDrift's best trained on all data, steer + drift
stage_full() {  # steer + acceleration + drift, from the autoencoder, the paper's data
  $PY train.py --config configs/full.py --workdir "$R/full" --config.data.store="$PAPER" \
    --config.init_encoder_from="$ENCODER" "${DT[@]}"
}
# Variants trained longer or with more context (a later flag overrides an earlier one).
LONG=(--config.train.steps="$DT_LONG_STEPS")
XL=(--config.train.steps="$DT_XL_STEPS" --config.train.eval_every=500
    --config.train.checkpoint_every=500)
K60=(--config.model.context_length=60)  # 60-step windows (3x the context)
stage_drift_long() { drift drift_long nodrift "${LONG[@]}"; }
stage_drift_xl() { drift drift_xl nodrift "${XL[@]}"; }
stage_drift_k60() { drift drift_k60 nodrift "${K60[@]}" "${LONG[@]}"; }
stage_drift_k60_xl() { drift drift_k60_xl nodrift "${K60[@]}" "${XL[@]}"; }
stage_drift_k60_s1() {  # drift_k60 again with another seed (initialisation of the new heads,
  # dropout, training order): how far apart two runs of one recipe land
  drift drift_k60_s1 nodrift "${K60[@]}" "${LONG[@]}" --config.seed=1 --config.data.shuffle_seed=1
}
stage_drift_k60_rtg10() {  # drift_k60 with returns-to-go divided by 10, not 100: two laps 10
  # steps apart differ by ~10 in return, 0.1 input units at scale 100, 1.0 at scale 10
  drift drift_k60_rtg10 nodrift "${K60[@]}" "${LONG[@]}" --config.model.rtg_scale=10
}
# Data mix: drift_k60's recipe on only the best 10 % of the training episodes by return (24
# episodes, all with drift, median 603 steps (597-605), every one faster than the noiseless
# coaches; the validation split is unchanged). Evaluated at its last checkpoint (@latest, step
# 3000, where every other K=60 run's best was): the validation split keeps the no-drift
# episodes, so its drift loss rises as the run learns the top episodes' drifting, and "best"
# would pick a barely trained step.
stage_drift_k60_top10() {
  drift drift_k60_top10 nodrift "${K60[@]}" "${LONG[@]}" --config.data.top_fraction=0.1
}
MIX=(--config.data.upweight_fraction=0.25 --config.data.upweight=4)  # every episode kept, the
# best 25 % by return sampled 4x as often (56 % of the windows)
stage_drift_k60_mix() { drift drift_k60_mix nodrift "${K60[@]}" "${LONG[@]}" "${MIX[@]}"; }
E2E=(--config.model.frozen_encoder=False --config.data.batch_size=8
     --config.optim.learning_rate=1e-4 --config.optim.warmup_steps=50
     --config.train.steps="${JAXKART_DT_E2E_STEPS:-800}")
# drift_k60's best with its image encoder trained end to end (the paper's way), 8 windows per
# step (each takes ~5x as long as a frozen 32-window step here), lr 1e-4; then the same on the
# data mix
stage_drift_k60_e2e() { drift drift_k60_e2e drift_k60 "${K60[@]}" "${E2E[@]}"; }
stage_drift_k60_e2e_mix() { drift drift_k60_e2e_mix drift_k60 "${K60[@]}" "${E2E[@]}" "${MIX[@]}"; }
# drift_k60_e2e_mix's best trained on (its validation loss was still falling at step 800) with a
# stronger mix on the fastest episodes (the best 10 % sampled 8x, about half the windows)
E2E_LONG=(--config.train.steps="${JAXKART_DT_E2E_LONG_STEPS:-1200}")
stage_drift_k60_e2e_mix10() {
  drift drift_k60_e2e_mix10 drift_k60_e2e_mix "${K60[@]}" "${E2E[@]}" "${E2E_LONG[@]}" \
    --config.data.upweight_fraction=0.1 --config.data.upweight=8
}
# ... on the drift-on episodes only (75 of the 300; the drift stages' data is a quarter drift-on,
# the paper's "all data" half): in closed loop the DTs above drift in 0.07-0.2 % of their steps
# against the drift coach's 6.4 %, see scripts/drift_calibration.py. Its validation split is
# drawn from the drift-on episodes, so it holds episodes drift_k60_e2e_mix trained on.
DRIFTON=(--config.data.episode_filter=drift --config.train.steps="${JAXKART_DT_DRIFTON_STEPS:-600}")
stage_drift_k60_e2e_drifton() {
  drift drift_k60_e2e_drifton drift_k60_e2e_mix "${K60[@]}" "${E2E[@]}" "${DRIFTON[@]}"
}
stage_drift_k60_e2e_drifton_s1() {  # the same with seed 1 (dropout, training order)
  drift drift_k60_e2e_drifton_s1 drift_k60_e2e_mix "${K60[@]}" "${E2E[@]}" "${DRIFTON[@]}" \
    --config.seed=1 --config.data.shuffle_seed=1
}
# ... with the past drift flags kept out of the action tokens (model.hidden_action_inputs): the
# DTs above copy their last drift flag (a drift run of the coach is many steps long), so in
# closed loop they never start drifting, and with a lower threshold never stop.
stage_drift_k60_e2e_nodriftin() {
  drift drift_k60_e2e_nodriftin drift_k60_e2e_mix "${K60[@]}" "${E2E[@]}" "${MIX[@]}" \
    --config.model.hidden_action_inputs="('drift',)"
}
stage_drift_k60_ft() {  # drift_k60's best trained on, at a third of the learning rate
  drift drift_k60_ft drift_k60 "${K60[@]}" --config.optim.learning_rate=1e-4 \
    --config.optim.warmup_steps=50 --config.train.steps="${JAXKART_DT_FT_STEPS:-1500}"
}
stage_full_long() {
  $PY train.py --config configs/full.py --workdir "$R/full_long" --config.data.store="$PAPER" \
    --config.init_encoder_from="$ENCODER" "${DT[@]}" --config.train.steps="$DT_LONG_STEPS"
}
stage_bc() {  # the FullModel's network without return conditioning
  $PY train.py --config configs/bc.py --workdir "$R/bc" --config.data.store="$PAPER" \
    --config.init_encoder_from="$ENCODER" "${DT[@]}"
}
stage_bc_top() {  # ... on the best 25% of the training episodes by return
  $PY train.py --config configs/bc.py --workdir "$R/bc_top25" --config.data.store="$PAPER" \
    --config.init_encoder_from="$ENCODER" --config.data.top_fraction=0.25 "${DT[@]}"
}

stage_eval() {
  $PY evaluate.py --runs "$RUNS" --out "$R/eval" --video --controllers \
"coach,coach_drift,ai,planner=planner:$R/planner,planner_steer=planner:$R/planner_steer,NoDriftModel=dt:$R/nodrift,\
DriftModel=dt:$R/drift,FullModel=dt:$R/full,BC=dt:$R/bc,BC_top25=dt:$R/bc_top25,\
planner_gray=planner:$R/planner_gray,planner_steer_gray=planner:$R/planner_steer_gray,\
DriftModel_long=dt:$R/drift_long,FullModel_long=dt:$R/full_long,\
DriftModel_long_t285=dt:$R/drift_long#target=285,DriftModel_long_t350=dt:$R/drift_long#target=350,\
FullModel_long_t285=dt:$R/full_long#target=285,\
DriftModel_long_t275=dt:$R/drift_long#target=275,DriftModel_xl=dt:$R/drift_xl#target=285,\
DriftModel_xl_t275=dt:$R/drift_xl#target=275,DriftModel_k60=dt:$R/drift_k60#target=285,\
DriftModel_k60_ft=dt:$R/drift_k60_ft#target=285,\
DriftModel_k60_t280=dt:$R/drift_k60#target=280,DriftModel_k60_t290=dt:$R/drift_k60#target=290,\
DriftModel_k60_t300=dt:$R/drift_k60#target=300,\
DriftModel_k60_xl=dt:$R/drift_k60_xl#target=285,DriftModel_k60_s1=dt:$R/drift_k60_s1#target=285,\
DriftModel_k60_rtg10=dt:$R/drift_k60_rtg10#target=285,\
DriftModel_k60_top10=dt:$R/drift_k60_top10@latest#target=285,\
DriftModel_k60_mix=dt:$R/drift_k60_mix@latest#target=285,\
DriftModel_k60_e2e=dt:$R/drift_k60_e2e#target=285,\
DriftModel_k60_e2e_mix=dt:$R/drift_k60_e2e_mix#target=285,\
DriftModel_k60_e2e_mix_dt-1=dt:$R/drift_k60_e2e_mix#target=285#drift_threshold=-1,\
DriftModel_k60_e2e_mix10=dt:$R/drift_k60_e2e_mix10#target=285,\
DriftModel_k60_e2e_drifton=dt:$R/drift_k60_e2e_drifton#target=285,\
DriftModel_k60_e2e_drifton_s1=dt:$R/drift_k60_e2e_drifton_s1#target=285,\
DriftModel_k60_e2e_nodriftin=dt:$R/drift_k60_e2e_nodriftin#target=285"
}

# The results stage copies and writes files itself: in a dry run (JAXKART_PY=echo) it prints
# those commands too, and touches nothing.
x() { if [ "$PY" = echo ]; then echo "$*"; else "$@"; fi; }
stage_results() {  # the tables, plots and training curves of this run, in results/
  x mkdir -p "$RESULTS/videos"
  x cp "$R/eval/results.md" "$R/eval/runs.csv" "$R/eval/summary.json" "$R/eval/"*.png "$RESULTS/"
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
  $PY scripts/plot_controllers.py "$R/eval/summary.json" --out "$RESULTS/median_steps_key.png" \
    --controllers "coach,coach_drift,ai,planner_steer,NoDriftModel,DriftModel,FullModel,BC,\
BC_top25,DriftModel_k60,DriftModel_k60_e2e_mix,DriftModel_k60_e2e_drifton,\
DriftModel_k60_e2e_drifton_s1"
  # the drift output against the coach's, offline (~2 min each; kept once written)
  for run in drift_k60_e2e_mix drift_k60_e2e_drifton; do
    out="$RESULTS/drift_calibration_${run#drift_k60_}.md"
    [ -f "$out" ] || $PY scripts/drift_calibration.py "$R/$run" --out "$out"
  done
  echo "results: $RESULTS"
}

ALL_STAGES=(collect ae ae_gray planner planner_steer planner_gray planner_steer_gray nodrift drift
  full drift_long full_long drift_xl drift_k60 drift_k60_xl drift_k60_s1 drift_k60_rtg10
  drift_k60_top10 drift_k60_mix drift_k60_e2e drift_k60_e2e_mix
  drift_k60_e2e_mix10 drift_k60_e2e_drifton drift_k60_e2e_drifton_s1 drift_k60_e2e_nodriftin
  drift_k60_ft bc bc_top eval results)
STAGES=("$@")
[ "${#STAGES[@]}" -gt 0 ] || STAGES=("${ALL_STAGES[@]}")
for stage in "${STAGES[@]}"; do
  if ! declare -F "stage_$stage" >/dev/null; then
    echo "paper_experiment.sh: error: unknown stage '$stage' (${ALL_STAGES[*]})" >&2
    exit 2
  fi
done
for stage in "${STAGES[@]}"; do
  echo "== $stage"
  "stage_$stage"
done
