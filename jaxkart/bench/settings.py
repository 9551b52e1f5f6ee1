"""The sizes of one benchmark run: paper-sized by default, tiny with --short, any of them given
on the command line (`python -m jaxkart.bench --help` lists them)."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field

MODES = ("trained", "frozen")  # the image encoder trained end to end, or frozen (embeddings)
MODEL_SIZES = ("paper", "tiny")


def _help(text: str, **kwargs):
    return field(metadata={"help": text}, **kwargs)


@dataclass(frozen=True)
class Settings:
    model: str = _help("model size: paper (configs/full.py) or tiny (configs/default.py's "
                       "tiny_model, 96x128 images)")
    batch: int = _help("train step: episodes per batch")
    time: int = _help("train step: steps per episode (the whole-episode context)")
    repeats: int = _help("train step: timed steps (the median is reported)")
    warmup: int = _help("train step: untimed steps after compilation")
    modes: tuple[str, ...] = _help("train and torch parts: the encoder trained end to end, "
                                   "frozen (cached embeddings) or both")
    conv_impl: tuple[str, ...] = _help(
        "train part: model.conv_impl, or several (e.g. xla,fast) whose timed steps alternate, "
        "so that a busy machine slows them alike; default the config's")
    attention_block: tuple[int, ...] = _help(
        "train part: model.attention_block (0: plain attention), or several (e.g. 0,300) "
        "compared the same way; default the config's")
    matmul_n: int = _help("flops part: the square f32 matmul [n, n] @ [n, n] of the peak")
    matmul_repeats: int = _help("flops part: timed matmuls (the best is the peak)")
    policy_steps: tuple[int, ...] = _help("policy part: episode steps timed")
    policy_reps: int = _help("policy part: timed acts from each of those steps")
    policy_max_steps: int = _help("policy part: the policy's episode length (kv-cache size)")
    window: int = _help("policy part: K of the K-window policy")
    naive_reps: int = _help("policy part: timed acts of the rerun-the-history policy per step")
    naive_max_step: int = _help("policy part: the last step the rerun-the-history policy is "
                                "timed at (its cost grows with the step)")
    game_max_steps: int = _help("game part: the step limit of an episode (a lap is ~600)")
    collector_workers: int = _help("game part: the parallel collector's workers")
    malloc: str = _help("the memory allocator of every part's process (system or tcmalloc)",
                        default="system")

    @classmethod
    def from_dict(cls, values: dict) -> Settings:
        """The inverse of dataclasses.asdict (JSON turns the tuples into lists)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


PAPER = Settings(model="paper", batch=1, time=600, repeats=5, warmup=2, modes=MODES,
                 conv_impl=(), attention_block=(), matmul_n=2048, matmul_repeats=10,
                 policy_steps=(10, 300, 1000, 1950), policy_reps=50, policy_max_steps=2000,
                 window=20, naive_reps=5, naive_max_step=1000, game_max_steps=1500,
                 collector_workers=2)
SHORT = dataclasses.replace(PAPER, model="tiny", time=8, repeats=2, matmul_n=256,
                            policy_steps=(2, 5, 9), policy_reps=3, policy_max_steps=16, window=4,
                            naive_reps=2, game_max_steps=60)

_AT_LEAST_0 = {"warmup", "attention_block"}  # every other number must be >= 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One --flag per field (default: the preset's value); tuples are comma lists."""
    for f in dataclasses.fields(Settings):
        default = getattr(PAPER, f.name)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, default=None,
                            help=f"{f.metadata['help']} (paper: {shown or 'none'}; --short: "
                            f"{_shown(getattr(SHORT, f.name))})")


def _shown(value) -> str:
    return (",".join(map(str, value)) or "none") if isinstance(value, tuple) else str(value)


def from_arguments(args: argparse.Namespace) -> Settings:
    """The preset (SHORT with --short, else PAPER) with the given flags; ValueError, with the
    flag's name, for a value that is not of the field's kind or out of range."""
    preset = SHORT if args.short else PAPER
    chosen = {}
    for f in dataclasses.fields(Settings):
        text = getattr(args, f.name)
        if text is None:
            continue
        flag, default = f"--{f.name.replace('_', '-')}", getattr(preset, f.name)
        kind = int if "int" in f.type else str  # the annotation, a string here
        items = [x.strip() for x in text.split(",") if x.strip()]
        try:
            values = tuple(kind(x) for x in items)
        except ValueError:
            raise ValueError(f"{flag} takes {kind.__name__}s, not {text!r}") from None
        if not isinstance(default, tuple):
            if len(values) != 1:
                raise ValueError(f"{flag} takes one value, not {text!r}")
            values = values[0]
        chosen[f.name] = values
    s = dataclasses.replace(preset, **chosen)
    check(s)
    return s


def check(s: Settings) -> None:
    """ValueError for settings that cannot run (each names its flag)."""
    for f in dataclasses.fields(Settings):
        value, flag = getattr(s, f.name), f"--{f.name.replace('_', '-')}"
        numbers = value if isinstance(value, tuple) else (value,)
        least = 0 if f.name in _AT_LEAST_0 else 1
        for x in numbers:
            if isinstance(x, int) and x < least:
                raise ValueError(f"{flag} must be >= {least}, not {x}")
    if s.model not in MODEL_SIZES:
        raise ValueError(f"--model must be one of {', '.join(MODEL_SIZES)}, not {s.model!r}")
    unknown = [m for m in s.modes if m not in MODES]
    if unknown or not s.modes:
        raise ValueError(f"--modes takes {' and/or '.join(MODES)}, not {','.join(s.modes)!r}")
    if not s.policy_steps:
        raise ValueError("--policy-steps needs at least one step")
    if min(s.policy_steps) > s.naive_max_step:
        raise ValueError(f"--policy-steps: none at or below --naive-max-step {s.naive_max_step}")
    last = max(s.policy_steps) + s.policy_reps
    if last > s.policy_max_steps:
        raise ValueError(f"--policy-steps up to {max(s.policy_steps)} plus --policy-reps "
                         f"{s.policy_reps} exceed --policy-max-steps {s.policy_max_steps}")


def model_config(size: str, time_steps: int, frozen: bool, **model_overrides):
    """The experiment config (configs/full.py, shipped with the package) at the paper's or the
    tiny size, its context `time_steps` long; `model_overrides` set model fields."""
    from configs import default, full

    config = full.get_config()
    if size == "tiny":
        default.tiny_model(config.model)
        config.model.image_shape = (96, 128, 3)
    config.model.frozen_encoder = frozen
    config.model.context_length = time_steps
    config.model.update(model_overrides)
    return config
