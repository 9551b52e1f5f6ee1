"""How a Decision Transformer's drift output compares with the coach's drifting, offline.

    .venv/bin/python scripts/drift_calibration.py runs/paper/drift_k60_e2e_mix \
        --out results/drift_calibration_e2e_mix.md

Runs the DT (eval mode, teacher forcing: the dataset's own actions and returns in the context)
over every step of its validation episodes, in tiled windows of its context length, and reports
per kind of episode (coach with drift on / off): the share of steps the coach drifted, the share
the DT's drift logit exceeds each threshold, and precision / recall against the coach. The
executed drift is logit > 0; a threshold below 0 drifts more often. `match` is the threshold
at which the DT drifts as often as the coach on the drift-on episodes. It imports the installed
jaxkart (scripts/setup.sh installs it: pip install -e .).
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from jaxkart import checkpoints, fileio, input_pipeline, models

THRESHOLDS = (-3.0, -2.5, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5)


def drift_logits(config, variables, episodes, batch_size: int):
    """{True: (logits, labels), False: ...} over every step of `episodes`, by meta drift."""
    model = models.DecisionTransformer(config.model)
    forward = jax.jit(lambda v, b: model.apply(v, b, train=False)["drift_logit"])
    length = config.model.context_length
    out = {True: ([], [], []), False: ([], [], [])}
    for episode in episodes:
        source = input_pipeline.SequenceSource(
            [episode], input_pipeline.tiled_windows([episode], length), length,
            config.data.pad_side)
        for batch in input_pipeline.eval_batches(source, batch_size=batch_size):
            logits = np.asarray(forward(variables, batch))
            mask = np.asarray(batch["mask"], bool)
            labels = np.asarray(batch["actions"])[..., 2] > 0.5
            # steps whose context (this window so far) holds no drift yet, the step itself
            # included: where a closed-loop DT that has not drifted yet stands
            fresh = np.cumsum(labels & mask, axis=1) - labels <= 0
            out[bool(episode.drift)][0].append(logits[mask])
            out[bool(episode.drift)][1].append(labels[mask])
            out[bool(episode.drift)][2].append(fresh[mask])
    return {k: tuple(np.concatenate(x) for x in v) for k, v in out.items() if v[0]}


def report(name: str, results: dict) -> str:
    lines = [f"# Drift output of {name} on its validation episodes (teacher forcing)", ""]
    for drift in (True, False):
        if drift not in results:
            continue
        logits, labels, _ = results[drift]
        lines += [f"## Coach with drift {'on' if drift else 'off'}: {len(labels)} steps, the "
                  f"coach drifted in {labels.mean():.4f} of them", "",
                  "| Threshold | DT drifts | Precision | Recall |", "| --- | --- | --- | --- |"]
        for threshold in THRESHOLDS:
            predicted = logits > threshold
            hits = int(np.sum(predicted & labels))
            precision = f"{hits / predicted.sum():.3f}" if predicted.any() else "-"
            recall = f"{hits / labels.sum():.3f}" if labels.any() else "-"
            lines.append(f"| {threshold:g} | {predicted.mean():.4f} | {precision} | {recall} |")
        lines.append("")
    if True in results:
        logits, labels, fresh = results[True]
        match = float(np.quantile(logits, 1.0 - labels.mean()))
        lines += [f"match: the DT drifts as often as the coach (drift on) at threshold "
                  f"{match:.2f}", ""]
        first = logits[fresh & labels]
        lines += ["## Before the first drift (no drift in the context yet)", "",
                  f"The coach's first drift of a window ({first.size} windows): the DT's drift "
                  "logit there, and the logits of every step before it (the coach did not "
                  "drift):", "",
                  "| Steps | n | 10 % | 50 % | 90 % | max |", "| --- | --- | --- | --- | --- | --- |"]
        rows = [("first drift (drift on)", first),
                ("before it (drift on)", logits[fresh & ~labels])]
        if False in results:
            rows.append(("every step (drift off)", results[False][0]))
        for name, values in rows:
            q = np.quantile(values, [0.1, 0.5, 0.9]) if values.size else [np.nan] * 3
            lines.append(f"| {name} | {values.size} | {q[0]:.2f} | {q[1]:.2f} | {q[2]:.2f} | "
                         f"{values.max() if values.size else np.nan:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", help="a DT's training workdir")
    parser.add_argument("--which", default="best", choices=("best", "latest"))
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--out", help="also write the report here (Markdown)")
    args = parser.parse_args(argv)
    try:
        config, variables = checkpoints.load_for_inference(args.workdir, args.which)
    except checkpoints.CheckpointError as error:
        print(f"drift_calibration: error: {error}", file=sys.stderr)
        return 2
    if config.task != "dt" or "drift" not in config.model.predict:
        print(f"drift_calibration: error: {args.workdir} is not a DT that predicts drift",
              file=sys.stderr)
        return 2
    _, val = input_pipeline.episode_splits(config)
    text = report(f"{args.workdir} ({args.which})",
                  drift_logits(config, variables, val, args.batch_size))
    print(text)
    if args.out:
        fileio.write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
