#!/usr/bin/env bash
# The main job on its SMALL DEFAULT, on a 2-core CPU: collect 8 laps, fine-tune the shipped
# Decision Transformer on them (its image encoder frozen, the embeddings cached), evaluate it
# beside the shipped model, the two coaches and the game AI, and print where the table, the
# figure and the videos are. (A DT trained from scratch on 8 laps does not drive: measured, all
# runs hit the time limit; the shipped model's experiments are the way to a new one.)
# Every step is resumable: rerun this script after an interruption and it continues.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
STORE="${JAXKART_STORE:-data/lighthouse_small}"
RUN="${JAXKART_RUN:-runs/small}"
MODEL="${JAXKART_MODEL:-results/lighthouse/model}"  # the shipped DT (python -m jaxkart.export)
DT_STEPS="${JAXKART_DT_STEPS:-300}"
RUNS="${JAXKART_EVAL_RUNS:-4}"
TARGET="${JAXKART_TARGET:-285}"

if [ ! -f "$MODEL/model.json" ]; then
  echo "main_job: error: no shipped model in $MODEL (model.json missing): restore it with" \
       "git checkout -- $MODEL" >&2
  exit 1
fi

echo "== 1/3 collect 8 laps ($STORE)"
$PY collect.py --config configs/collect_small.py --config.store="$STORE"

echo "== 2/3 fine-tune the shipped DT on them ($RUN/drift, $DT_STEPS steps, its encoder frozen)"
$PY train.py --config configs/drift.py --workdir "$RUN/drift" \
  --config.data.store="$STORE" --config.init_from="$MODEL" \
  --config.model.frozen_encoder=True --config.data.window=sliding \
  --config.model.context_length=60 --config.data.batch_size=16 \
  --config.optim.learning_rate=1e-4 --config.optim.warmup_steps=20 \
  --config.optim.schedule=cosine --config.optim.end_learning_rate_fraction=0.1 \
  --config.train.steps="$DT_STEPS" --config.train.eval_every=100 \
  --config.train.checkpoint_every=100 --config.train.max_eval_batches=20

echo "== 3/3 evaluate ($RUN/eval, $RUNS runs per controller)"
$PY evaluate.py --controllers \
  "dt_small=dt:$RUN/drift#target=$TARGET,shipped=dt:$MODEL#target=$TARGET,coach,coach_drift,ai" \
  --runs "$RUNS" --video --out "$RUN/eval"

cat <<MSG

This was the SMALL DEFAULT: 8 laps, a few minutes of training on a CPU. dt_small is the DT this
run trained: the shipped model fine-tuned on those 8 laps; "shipped" is the model in $MODEL. The experiments behind the shipped model:
python -m jaxkart.experiment configs/lighthouse/closed_loop.py --list, and docs/experiments.md.
  table:  $RUN/eval/results.md
  figure: $RUN/eval/median_steps.png
  videos: $RUN/eval/videos/ (run 0 of each controller)
MSG
