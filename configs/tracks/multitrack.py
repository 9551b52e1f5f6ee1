"""The multi-track experiment: coach episodes on the 10 training tracks, RGB and grayscale
encoders (autoencoder, then the aim-point planner) and one DriftModel for all of them, each
from its own encoder.

    python -m jaxkart.experiment configs/tracks/multitrack.py

Evaluation on every race track (training and held out) is configs/tracks/baselines.py's, with
these models' rows added.
"""

from configs.tracks import collect, split

STORES = ",".join(collect.store(t) for t in split.TRAIN)
R = "runs/tracks"
COMMON = ["--config.train.progress_bar=False", f"--config.data.store={STORES}"]
GRAY = "--config.model.grayscale=True"
MAX_TIMESTEP = 2600


def train(name, config, *args):
    return dict(name=name, run="train", config=config, workdir=f"{R}/{name}",
                args=[*COMMON, *args])


def encoders(suffix: str, *gray: str) -> list[dict]:
    return [
        train(f"ae{suffix}", "configs/autoencoder.py", "--config.train.steps=3000", *gray),
        train(f"planner{suffix}", "configs/planner.py", f"--config.init_encoder_from={R}/ae{suffix}",
              "--config.train.steps=3000", "--config.loss.planner_steer_speed=0", *gray),
        train(f"planner_steer{suffix}", "configs/planner.py",
              f"--config.init_from={R}/planner{suffix}", "--config.train.steps=1500",
              "--config.loss.planner_steer_speed=15", *gray),
    ]


def dt(suffix: str, *gray: str) -> dict:
    return train(f"drift{suffix}", "configs/drift.py", *gray,
                 f"--config.init_encoder_from={R}/planner_steer{suffix}",
                 "--config.model.frozen_encoder=True", "--config.model.context_length=60",
                 "--config.data.window=sliding", "--config.data.batch_size=32",
                 "--config.optim.learning_rate=3e-4", "--config.optim.warmup_steps=100",
                 "--config.optim.schedule=cosine", "--config.train.steps=3000",
                 "--config.train.eval_every=250", "--config.train.checkpoint_every=250",
                 # the longest held-out time limit (black_forest's 2,525 steps) must fit
                 f"--config.model.max_timestep={MAX_TIMESTEP}",
                 f"--config.embedding_cache={R}/embeddings{suffix}")


SHIPPED = "results/lighthouse/model"


def dt_from_shipped(suffix: str = "", *gray: str) -> dict:
    """The shipped lighthouse DT fine-tuned end to end on every training track (its encoder
    trained too): the DT from the tracks' own frozen encoder (dt()) followed the coach's steer
    poorly (see docs/environment.md, "Every race track"). Grayscale starts from the same RGB
    model, its first kernel summed over the colours (jaxkart.training's init_from)."""
    return train(f"drift_shipped{suffix}", "configs/drift.py", *gray,
                 f"--config.init_from={SHIPPED}",
                 "--config.model.frozen_encoder=False", "--config.model.context_length=60",
                 "--config.data.window=sliding", "--config.data.batch_size=8",
                 "--config.data.action_labels=expert_steer",
                 "--config.optim.learning_rate=1e-4", "--config.optim.warmup_steps=50",
                 "--config.optim.schedule=cosine", "--config.optim.end_learning_rate_fraction=0.1",
                 "--config.train.steps=600", "--config.train.eval_every=200",
                 "--config.train.checkpoint_every=100", "--config.train.max_eval_batches=40",
                 f"--config.model.max_timestep={MAX_TIMESTEP}")


# The shipped DT trained on with its encoder frozen (the embeddings cached): drift_shipped_frozen
# here and every DAgger round of configs/tracks/dagger.py.
FROZEN_SHIPPED = ["--config.model.frozen_encoder=True", "--config.model.context_length=60",
                  "--config.data.window=sliding", "--config.data.batch_size=16",
                  "--config.optim.learning_rate=1e-4", "--config.optim.warmup_steps=20",
                  "--config.optim.schedule=cosine",
                  "--config.optim.end_learning_rate_fraction=0.1",
                  "--config.train.max_eval_batches=20", f"--config.model.max_timestep={MAX_TIMESTEP}",
                  f"--config.embedding_cache={R}/embeddings_shipped"]


def shipped_frozen() -> dict:
    """The shipped lighthouse DT trained on every training track with its encoder frozen: the
    learner of the first DAgger round (configs/tracks/dagger.py)."""
    return train("drift_shipped_frozen", "configs/drift.py", f"--config.init_from={SHIPPED}",
                 *FROZEN_SHIPPED, "--config.train.steps=1000", "--config.train.eval_every=250",
                 "--config.train.checkpoint_every=250")


def stages():
    out = [dict(name=f"collect_{t}", run="collect", config=f"configs/tracks/collect.py:{t}")
           for t in split.TRAIN]
    # each RGB model before its grayscale twin, so it can be evaluated while that trains
    return (out + [shipped_frozen(), dt_from_shipped(), dt_from_shipped("_gray", GRAY)]
            + encoders("") + [dt("")]
            + encoders("_gray", GRAY) + [dt("_gray", GRAY)])
