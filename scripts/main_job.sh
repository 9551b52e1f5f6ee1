#!/usr/bin/env bash
# The main job on its SMALL DEFAULT, a demonstration of the whole pipeline on a 2-core CPU:
# collect 8 laps, pretrain the encoder briefly, train a Decision Transformer briefly (encoder
# frozen, its embeddings cached), evaluate it against the coach and the game AI, print the table.
# Every step is resumable: rerun this script after an interruption and it continues.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
STORE="${JAXKART_STORE:-data/lighthouse_small}"
RUN="${JAXKART_RUN:-runs/small}"
AE_STEPS="${JAXKART_AE_STEPS:-600}"
DT_STEPS="${JAXKART_DT_STEPS:-2500}"
RUNS="${JAXKART_EVAL_RUNS:-4}"

echo "== 1/4 collect ($STORE)"
$PY collect.py --config configs/collect_small.py --config.store="$STORE"

echo "== 2/4 pretrain the image autoencoder ($RUN/ae, $AE_STEPS steps)"
$PY train.py --config configs/autoencoder.py --workdir "$RUN/ae" \
  --config.data.store="$STORE" --config.train.steps="$AE_STEPS" \
  --config.optim.warmup_steps=30 --config.train.eval_every=100 \
  --config.train.checkpoint_every=100 --config.train.max_eval_batches=10

echo "== 3/4 train the Decision Transformer ($RUN/full, $DT_STEPS steps)"
$PY train.py --config configs/full.py --workdir "$RUN/full" \
  --config.data.store="$STORE" --config.init_encoder_from="$RUN/ae" \
  --config.model.frozen_encoder=True --config.data.window=sliding \
  --config.model.context_length=32 --config.data.batch_size=8 \
  --config.optim.learning_rate=3e-4 --config.optim.warmup_steps=40 \
  --config.train.steps="$DT_STEPS" --config.train.eval_every=250 \
  --config.train.checkpoint_every=250

echo "== 4/4 evaluate ($RUN/eval, $RUNS runs per controller)"
$PY evaluate.py --controllers "dt_small=dt:$RUN/full,coach,coach_drift,ai" --runs "$RUNS" \
  --out "$RUN/eval"

cat <<MSG

This was the SMALL DEFAULT: a demonstration that every stage runs (8 episodes, minutes of
training on a CPU). It is not the paper's experiment: bash scripts/paper_experiment.sh runs that
(results/README.md). It uses
configs/collect_paper.py and configs/collect_nodrift.py (data), configs/autoencoder.py, and
configs/nodrift.py, configs/drift.py, configs/full.py (models), evaluated with 20 runs per
controller: see the README.
Results of this run: $RUN/eval/results.md, $RUN/eval/median_steps.png
MSG
