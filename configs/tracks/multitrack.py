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
                 f"--config.embedding_cache={R}/embeddings{suffix}")


def stages():
    out = [dict(name=f"collect_{t}", run="collect", config=f"configs/tracks/collect.py:{t}")
           for t in split.TRAIN]
    return out + encoders("") + encoders("_gray", GRAY) + [dt(""), dt("_gray", GRAY)]
