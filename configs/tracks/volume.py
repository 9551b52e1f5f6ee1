"""Is it the number of a track's laps? One new training track (zengarden) with five times the
multi-track set's 30 coach laps, and the shipped lighthouse DT trained on them.

    python -m jaxkart.experiment configs/tracks/volume.py

Session 10 found no DT that drives zengarden from its 30 laps, frozen encoder or end to end;
lighthouse took 300 laps before its DT drove. Here: 150 more zengarden laps (the same mix of
drift and noise, collect.py:zengarden_x5), the shipped DT trained on them with its encoder
frozen (multitrack.py's recipe for the first DAgger learner, on one track) and end to end,
then a screen on race seeds 9000+ (no evaluation uses them): 10 runs each, beside the coaches
and the AI; the end-to-end model, which drove, then on the protocol (seeds 1234+).
"""

from configs.tracks import collect, evaluate_models, multitrack

TRACK = "zengarden"
STORE = collect.store(f"{TRACK}_x5")
R = "runs/tracks/volume"
TARGET = f"#target_per_metre={evaluate_models.TARGET_PER_METRE}"
LABELS = "--config.data.action_labels=expert_steer"  # the coach's own steer, noise or none


# The end-to-end recipe: multitrack.py's frozen one with the encoder trained, batch 8 (also
# configs/tracks/end_to_end.py's).
END_TO_END = [*(a for a in multitrack.FROZEN_SHIPPED
                if not a.startswith(("--config.model.frozen_encoder", "--config.embedding_cache",
                                     "--config.data.batch_size"))),
              "--config.model.frozen_encoder=False", "--config.data.batch_size=8"]


def train(name: str, *args: str, workdir: str | None = None, store: str = STORE,
          init_from: str = multitrack.SHIPPED) -> dict:
    """A DriftModel stage on `store`'s laps with the coach's steer as labels, from `init_from`."""
    return dict(name=name, run="train", config="configs/drift.py",
                workdir=workdir or f"{R}/{name}",
                args=["--config.train.progress_bar=False", f"--config.data.store={store}",
                      f"--config.init_from={init_from}", LABELS, *args])


def stages():
    frozen = [a.replace(f"{multitrack.R}/embeddings_shipped", f"{R}/embeddings")
              for a in multitrack.FROZEN_SHIPPED]
    return [
        dict(name=f"collect_{TRACK}_x5", run="collect",
             config=f"configs/tracks/collect.py:{TRACK}_x5"),
        train("frozen", *frozen, "--config.train.steps=1500", "--config.train.eval_every=250",
              "--config.train.checkpoint_every=250"),
        dict(name="screen_frozen", run="evaluate",
             args=["--controllers", f"coach,coach_drift,ai,frozen=dt:{R}/frozen{TARGET}",
                   "--track", TRACK, "--runs", "10", "--base_seed", "9000",
                   "--out", f"{R}/screen"]),
        train("end_to_end", *END_TO_END, "--config.train.steps=1000",
              "--config.train.eval_every=250", "--config.train.checkpoint_every=100"),
        dict(name="screen_end_to_end", run="evaluate",
             args=["--controllers", f"coach,coach_drift,ai,frozen=dt:{R}/frozen{TARGET},"
                   f"end_to_end=dt:{R}/end_to_end{TARGET}",
                   "--track", TRACK, "--runs", "10", "--base_seed", "9000",
                   "--out", f"{R}/screen"]),
        # The protocol as it is on the track (20 runs, seeds 1234+), beside the coaches and
        # the AI: after the screen above picked the model, not before.
        dict(name="eval_end_to_end", run="evaluate",
             args=["--controllers", f"coach,coach_drift,ai,DriftModel_{TRACK}=dt:{R}/end_to_end"
                   f"{TARGET}", "--track", TRACK, "--runs", "20", "--out", f"{R}/eval"]),
    ]
