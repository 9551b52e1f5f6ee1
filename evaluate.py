r"""Evaluates controllers on the paper's protocol, resumably. See jaxkart/evaluate.py.

    python evaluate.py --controllers coach,coach_drift,ai --runs 20 --track lighthouse --out eval/
    python evaluate.py --controllers full=dt:runs/full@best,dt:runs/nodrift@latest,coach \
        --out eval_dt/ --video

Rerunning the same command continues an interrupted evaluation; --no-perturb turns the start
perturbation off (the unperturbed lap is reported either way).
"""

import sys

from absl import app, flags
from absl import logging as absl_logging

_CONTROLLERS = flags.DEFINE_list(
    "controllers", ["coach", "coach_drift", "ai"],
    "Comma-separated: coach (drift off), coach_drift, ai, [NAME=]dt:<workdir>[@best|@latest].")
_OUT = flags.DEFINE_string("out", None, "Output directory (created; rerun to resume).")
_RUNS = flags.DEFINE_integer("runs", 20, "Runs per controller; run r uses seed base_seed + r.")
_TRACK = flags.DEFINE_string("track", "lighthouse", "Track.")
_MAX_STEPS = flags.DEFINE_integer(
    "max_steps", None, "Time limit in steps (default: the track's, 850 steps per 880 m of its "
    "laps, so lighthouse gets the paper's 850).")
_TARGET_RETURN = flags.DEFINE_float("target_return", 500.0,
                                    "The DT's first return-to-go (paper: 500).")
_PERTURB = flags.DEFINE_boolean(
    "perturb", True, "Perturb each run's start with seeded random steering after the countdown "
    "(--no-perturb: off).")
_PERTURB_MAX_STEPS = flags.DEFINE_integer("perturb_max_steps", 15,
                                          "Perturbation: 1 to this many steps.")
_BASE_SEED = flags.DEFINE_integer("base_seed", 1234, "Run r uses seed base_seed + r.")
_LAPS = flags.DEFINE_integer("laps", 1, "Laps per run.")
_DIFFICULTY = flags.DEFINE_integer("difficulty", 0, "Race difficulty (AI level, top speed).")
_WORKERS = flags.DEFINE_integer("workers", 0, "Worker processes, one game each (0: per core).")
_VIDEO = flags.DEFINE_boolean("video", False, "Write run 0 of each controller as a video.")
_SHARD = flags.DEFINE_string(
    "shard", "0/1", "i/n: play only this machine's share of the runs, so n machines sharing "
    "--out fill it together (the last one to finish writes the report).")
_VIDEO_FORMAT = flags.DEFINE_enum("video_format", "mp4", ["mp4", "gif"], "Video format.")

# GNU-style spellings of absl's --noflag.
_ALIASES = {"--no-perturb": "--noperturb", "--no-video": "--novideo"}


def main(argv):
    if len(argv) > 1:
        sys.exit(f"evaluate.py: error: unexpected arguments {argv[1:]}; see --help")
    if not _OUT.value:
        sys.exit("evaluate.py: error: --out is required")
    # JAX and Orbax log at INFO (backends, every checkpoint read): keep warnings only.
    absl_logging.set_verbosity(absl_logging.WARNING)
    from jaxkart import evaluate as evaluate_lib

    try:
        index, sep, count = _SHARD.value.partition("/")
        shard = (int(index), int(count)) if sep else None
    except ValueError:
        shard = None
    if shard is None:
        sys.exit(f"evaluate.py: error: --shard must be i/n (e.g. 0/2 and 1/2 on two machines), "
                 f"not {_SHARD.value!r}")
    try:
        evaluate_lib.evaluate(
            _CONTROLLERS.value, _OUT.value, runs=_RUNS.value, track=_TRACK.value,
            max_steps=_MAX_STEPS.value, target_return=_TARGET_RETURN.value,
            perturb=_PERTURB.value, perturb_max_steps=_PERTURB_MAX_STEPS.value,
            base_seed=_BASE_SEED.value, laps=_LAPS.value, difficulty=_DIFFICULTY.value,
            workers=_WORKERS.value, video=_VIDEO_FORMAT.value if _VIDEO.value else None,
            shard=shard)
    except evaluate_lib.EvaluationError as e:
        sys.exit(f"evaluate.py: error: {e}")


if __name__ == "__main__":
    app.run(main, argv=[_ALIASES.get(arg, arg) for arg in sys.argv])
