"""Evaluation of controllers on the paper's protocol: tables, plots, videos; resumable.

    python evaluate.py --controllers coach,coach_drift,ai,full=dt:runs/full@best --out eval/

Protocol (the paper's, Table 7): `runs` runs per controller on one track, run r uses seed
base_seed + r (1234 + r) for every controller, a time limit of `max_steps` (850), the DT starts
from `target_return` (500), lowered by each reward received. Steps are env steps to the finish
(a run that does not finish counts max_steps; the finish rate says how many did).

Start perturbation: with one kart the game is deterministic, so a deterministic controller
would drive the same lap for every seed. When the kart can first move (the end of the ~50-step
countdown), run r's seed draws 1-`perturb_max_steps` steps of uniform random steering with
full acceleration, the same for every controller, before the controller takes over; they count
in the run's steps. The game AI cannot be perturbed: pystk2 0.4.0 takes no action for an
AI-controlled kart ("Expected 0 actions, got 1"), but its race already differs with the seed.
The unperturbed lap (seed base_seed, no perturbation) of each controller is reported apart.

Controllers: "coach" (the aim-point coach, drift off: the paper's NoDriftBaseline heuristic),
"coach_drift" (drift on: the paper's Baseline), "ai" (the game's AI), any number of
Decision Transformers "[NAME=]dt:<workdir>[@best|@latest][#target=R][#drift_threshold=L]" (R:
that DT's own target return, instead of --target_return; for a sweep, one name per target; L:
it drifts when its drift logit exceeds L, not 0), and aim-point planners
"[NAME=]planner:<workdir>[@best|@latest]" (the coach's heuristic, drift on, driving from the
aim point a trained CNN predicts from the frame; "planner_nodrift:" never drifts). DTs and
planners are rendered; the others run without graphics. Each episode runs in a worker process
(one game per process); every game AI episode runs as the first race of a new process, because
the AI's race depends on the races its process ran before (the coach's and the DT's do not), so
its runs are reproducible.

The output directory holds::

    evaluation.json           the protocol and the controllers' specs (a rerun must match)
    runs/<controller>/run_0000.json, ..., unperturbed.json   one finished run each (atomic)
    runs.csv, summary.json, results.md, median_steps.png, median_return.png
    videos/<controller>.mp4   with --video: run 0 of each controller

results.md (and summary.json) also pair every controller with the coaches run by run: same seed,
same start perturbation, so the comparison is paired (faster / tied / slower runs, the median
difference, and an exact sign test), which two medians of 20 runs each cannot show. The steps
table's drift share is the fraction of the controller's steps whose executed action drifted
(each run records its drift_steps; "-" for the game AI, whose actions are not seen, and for runs
recorded before the count).

Rerunning the same command runs only the missing runs (finished ones are kept as they are) and
rebuilds the summary from all finished runs. A different protocol is refused.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from jaxkart import fileio, workers
from jaxkart.workers import MAX_ATTEMPTS

FORMAT_VERSION = 1
PROTOCOL_FILE = "evaluation.json"
RUNS_DIR = "runs"
VIDEOS_DIR = "videos"
UNPERTURBED = "unperturbed"
IMAGE_SHAPE = (96, 128, 3)
BUILTIN_CONTROLLERS = {
    "coach": "aim-point coach, drift off",
    "coach_drift": "aim-point coach, drift on",
    "ai": "the game's AI",
}
CONTROLLER_HELP = ("use coach, coach_drift, ai, "
                   "[NAME=]dt:<workdir>[@best|@latest][#target=R][#drift_threshold=L] or "
                   "[NAME=]planner[_nodrift]:<workdir>[@best|@latest] (comma-separated)")
# Controllers loaded from a training workdir: kind -> the kind of the spec.
WORKDIR_CONTROLLERS = {"dt": "dt", "planner": "planner", "planner_nodrift": "planner"}
STAT_NAMES = ("mean", "median", "std", "max", "min", "range")
DIFFICULTIES = (0, 1, 2)  # the race difficulties the game takes (jaxkart.env)


class EvaluationError(RuntimeError):
    """Bad input to an evaluation (a clear, one-line reason); nothing was written."""


# ----------------------------------------------------------------------------------------------
# Controllers and the protocol.

@dataclass(frozen=True)
class ControllerSpec:
    """A controller to evaluate. kind: "coach", "coach_drift", "ai", "dt" or "planner"."""

    name: str  # shown in the tables; also its directory under runs/ (sanitised)
    kind: str
    workdir: str | None = None  # dt, planner: the training workdir
    which: str = "best"  # dt, planner: "best" (lowest validation loss) or "latest" checkpoint
    image_shape: tuple[int, int, int] = IMAGE_SHAPE  # rendered frame size (a model's own)
    checkpoint_step: int | None = None  # dt, planner: the step of the checkpoint evaluated
    drift: bool = True  # planner: the coach's heuristic may drift (planner_nodrift: never)
    target_return: float | None = None  # dt: its own first return-to-go (None: the protocol's)
    drift_threshold: float | None = None  # dt: drift when the logit exceeds it (None: 0)

    @property
    def render(self) -> bool:
        """Whether its episodes need images (the DT and the planner drive from them)."""
        return self.kind in ("dt", "planner")

    @property
    def env_controller(self) -> str:
        return "ai" if self.kind == "ai" else "agent"

    @property
    def perturbable(self) -> bool:
        """The game AI takes no actions from us, so its start cannot be perturbed."""
        return self.kind != "ai"

    @property
    def dirname(self) -> str:
        return safe_name(self.name)

    def describe(self) -> dict:
        """What identifies its runs (evaluation.json): a rerun under one name must match."""
        out = {"kind": self.kind}
        if self.kind in ("dt", "planner"):
            out.update(workdir=self.workdir, which=self.which,
                       checkpoint_step=self.checkpoint_step,
                       image_shape=list(self.image_shape))
        if self.kind == "planner":
            out["drift"] = self.drift
        if self.target_return is not None:
            out["target_return"] = self.target_return
        if self.drift_threshold is not None:
            out["drift_threshold"] = self.drift_threshold
        return out

    def effective_target_return(self, protocol: Protocol) -> float:
        return protocol.target_return if self.target_return is None else self.target_return


def repo_relative(path) -> str:
    """A workdir as results record it: relative to the current directory (the repository) when
    it lies inside it, else absolute; so results do not name the machine they ran on."""
    absolute = Path(path).absolute()
    try:
        return absolute.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return str(absolute)


def _same_paths(described: dict) -> dict:
    """A controller's description with its workdir resolved (an evaluation recorded with the
    absolute path matches the same workdir named relatively)."""
    if "workdir" not in described:
        return described
    return dict(described, workdir=str(Path(described["workdir"]).absolute().resolve()))


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "controller"


DT_OPTIONS = ("target", "drift_threshold")  # "#key=value" after a dt: controller's workdir


def _dt_options(text: str, options: str, prefix: str) -> dict[str, float]:
    """"target=285#drift_threshold=-1" -> {"target": 285.0, "drift_threshold": -1.0}."""
    values = {}
    for option in options.split("#"):
        key, _, value = option.partition("=")
        try:
            number = float(value) if key in DT_OPTIONS and key not in values else None
        except ValueError:
            number = None
        if number is None or not np.isfinite(number):
            raise EvaluationError(f"controller {text!r}: after '#' give target=<a number> or "
                                  f"drift_threshold=<a number>, each once, e.g. "
                                  f"dt:runs/full#target=300#drift_threshold=-1")
        values[key] = number
    if prefix != "dt":
        raise EvaluationError(f"controller {text!r}: #{'/#'.join(values)}= is for dt: "
                              f"controllers only (a planner has no return to condition on)")
    return values


def parse_controller(text: str) -> ControllerSpec:
    """"coach" | "coach_drift" | "ai" |
    "[NAME=]<kind>:<workdir>[@best|@latest][#target=R][#drift_threshold=L]"
    -> a spec, kind one of dt, planner, planner_nodrift (the # options: dt only).

    The default name is "<kind>:<workdir's basename>" (plus "@latest" for the latest
    checkpoint).
    """
    text = text.strip()
    if text in BUILTIN_CONTROLLERS:
        return ControllerSpec(name=text, kind=text)
    match = re.fullmatch(rf"(?:([^=]*)=)?({'|'.join(WORKDIR_CONTROLLERS)}):(.*)", text)
    if not match or not match.group(3):
        raise EvaluationError(f"unknown controller {text!r}: {CONTROLLER_HELP}")
    name, prefix, workdir = match.group(1) or "", match.group(2), match.group(3)
    named = match.group(1) is not None
    options = {}
    if "#" in workdir:
        workdir, option_text = workdir.split("#", 1)
        options = _dt_options(text, option_text, prefix)
    target_return = options.get("target")
    drift_threshold = options.get("drift_threshold")
    which = "best"
    match = re.fullmatch(r"(.*)@(best|latest)", workdir)
    if match:
        workdir, which = match.group(1), match.group(2)
    elif re.search(r"@\w+$", workdir):
        raise EvaluationError(f"controller {text!r}: the checkpoint must be @best or @latest")
    if not workdir:
        raise EvaluationError(f"controller {text!r} names no workdir: {CONTROLLER_HELP}")
    if not name:
        name = (f"{prefix}:{Path(workdir).name or workdir}"
                + ("@latest" if which == "latest" else ""))
    if target_return is not None and not named:
        name += f"#target={target_return:g}"
    if drift_threshold is not None and not named:
        name += f"#drift_threshold={drift_threshold:g}"
    return ControllerSpec(name=name, kind=WORKDIR_CONTROLLERS[prefix],
                          workdir=repo_relative(workdir), which=which,
                          drift=prefix != "planner_nodrift", target_return=target_return,
                          drift_threshold=drift_threshold)


def parse_controllers(items) -> list[ControllerSpec]:
    """A list of controller strings (or specs), or one comma-separated string -> specs."""
    if isinstance(items, str):
        items = [s for s in items.split(",") if s.strip()]
    specs = [s if isinstance(s, ControllerSpec) else parse_controller(s) for s in items]
    if not specs:
        raise EvaluationError(f"no controllers given: {CONTROLLER_HELP}")
    seen = {}
    for spec in specs:
        if spec.dirname in seen:
            raise EvaluationError(
                f"two controllers are both named {spec.name!r}"
                + (f" (as {seen[spec.dirname]!r})" if seen[spec.dirname] != spec.name else "")
                + "; name them: NAME=<kind>:<workdir>")
        seen[spec.dirname] = spec.name
    return specs


@dataclass(frozen=True)
class Protocol:
    """Everything that makes two evaluations' runs comparable (a rerun must match it)."""

    track: str = "lighthouse"
    laps: int = 1
    difficulty: int = 0  # race difficulty: the AI's level and every kart's top speed
    max_steps: int = 850  # the time limit (reference evaluation: 850)
    target_return: float = 500.0  # the DT's first return-to-go (reference: 500)
    perturb: bool = True  # perturb each run's start (see the module docstring)
    perturb_max_steps: int = 15  # perturbation: 1 to this many steps of random steering
    base_seed: int = 1234  # run r uses seed base_seed + r

    def to_dict(self) -> dict:
        return {"format_version": FORMAT_VERSION, **asdict(self)}


def perturbation(seed: int, max_steps: int = 15) -> np.ndarray:
    """Run `seed`'s start perturbation: steer values float64 [n], n in [1, max_steps].

    The same for every controller (it depends on the seed only).
    """
    rng = np.random.default_rng([seed, 0x5EED])
    n = int(rng.integers(1, max_steps + 1))
    return rng.uniform(-1.0, 1.0, n)


# ----------------------------------------------------------------------------------------------
# One episode (worker side).

def make_actor(spec: ControllerSpec, protocol: Protocol):
    """The actor (jaxkart.actors) that drives `spec`'s episodes."""
    from jaxkart import actors

    if spec.kind == "coach":
        return actors.CoachActor(drift=False)
    if spec.kind == "coach_drift":
        return actors.CoachActor(drift=True)
    if spec.kind == "ai":
        return actors.GameAIActor(difficulty=protocol.difficulty)
    if spec.kind == "dt":
        from jaxkart import checkpoints, policy  # lazily: only DT workers need JAX

        config, variables = checkpoints.load_for_inference(spec.workdir, spec.which)
        pol = policy.make_policy_fn(config, variables,
                                    target_return=spec.effective_target_return(protocol),
                                    max_steps=protocol.max_steps,
                                    drift_threshold=spec.drift_threshold or 0.0)
        return actors.PolicyActor(pol, {"workdir": spec.workdir})
    if spec.kind == "planner":
        from jaxkart import checkpoints, planner  # lazily: only planner workers need JAX

        config, variables = checkpoints.load_for_inference(spec.workdir, spec.which)
        return actors.PlannerActor(planner.make_planner_fn(config, variables, drift=spec.drift),
                                   {"workdir": spec.workdir})
    raise EvaluationError(f"unknown controller kind {spec.kind!r}")


def play_episode(env, actor, *, seed: int, steer_perturbation: np.ndarray | None,
                 target_return: float, frames: list | None = None, progress=None) -> dict:
    """One evaluation episode of `actor` in `env`: its run record (jaxkart.rollout.run_episode).

    steer_perturbation: steer values [n] applied (with acceleration 1) from the first step at
    which the kart can move, instead of the actor's actions; the actor still sees every
    observation and reward, and a DT's context holds the applied actions. None: none.
    """
    from jaxkart import rollout

    return rollout.run_episode(env, actor, seed=seed, target_return=target_return,
                               steer_perturbation=steer_perturbation, frames=frames,
                               progress=progress).record


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to play: a run of the protocol, the unperturbed lap, or a video replay."""

    controller: ControllerSpec
    run: int | None  # None: the unperturbed lap
    seed: int
    perturb: bool
    render: bool
    record_path: str | None = None  # write the run record here (None: a video-only replay)
    video_path: str | None = None  # write the episode's frames here as a video

    @property
    def label(self) -> str:
        return f"{self.controller.name} {UNPERTURBED if self.run is None else f'run {self.run}'}"


_WORKER: dict = {}


def _worker_init(protocol: Protocol, render: bool, image_shape) -> None:
    # A DT's worker runs JAX; Xvfb's start (fork + exec) then warns for nothing.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    _WORKER.update(protocol=protocol, render=render, image_shape=tuple(image_shape), envs={},
                   actors={})


def _worker_env(kind: str):
    """This process's environment for "agent" or "ai" (one game per process, reused)."""
    from jaxkart.env import SuperTuxKartEnv

    envs, protocol = _WORKER["envs"], _WORKER["protocol"]
    if kind not in envs:
        envs[kind] = SuperTuxKartEnv(track=protocol.track, laps=protocol.laps,
                                     render=_WORKER["render"], max_steps=protocol.max_steps,
                                     controller=kind, difficulty=protocol.difficulty,
                                     image_shape=_WORKER["image_shape"])
    return envs[kind]


class FatalEvaluationError(workers.FatalTaskError):
    """A worker's error that a retry cannot fix (bad track, checkpoint, game set-up)."""


def run_job(job: EpisodeJob) -> dict:
    """Worker: plays `job`, writes its record (atomically) and video; returns the record."""
    from jaxkart.game import GameSetupError

    protocol: Protocol = _WORKER["protocol"]
    spec = job.controller
    try:
        env = _worker_env(spec.env_controller)
        if spec.name not in _WORKER["actors"]:
            _WORKER["actors"][spec.name] = make_actor(spec, protocol)
    except (ValueError, GameSetupError, ImportError) as e:
        raise FatalEvaluationError(f"{spec.name}: {type(e).__name__}: {e}") from None
    except Exception as e:
        if type(e).__name__ == "CheckpointError":
            raise FatalEvaluationError(f"{spec.name}: {e}") from None
        raise
    actor = _WORKER["actors"][spec.name]
    steers = (perturbation(job.seed, protocol.perturb_max_steps)
              if job.perturb and spec.perturbable else None)
    frames = [] if job.video_path else None
    target_return = spec.effective_target_return(protocol)
    record = play_episode(env, actor, seed=job.seed, steer_perturbation=steers,
                          target_return=target_return, frames=frames, progress=workers.report)
    record = {"controller": spec.name, "kind": spec.kind,
              "run": UNPERTURBED if job.run is None else job.run,
              "perturbed": bool(job.perturb and spec.perturbable), **record,
              "checkpoint_step": spec.checkpoint_step, "rendered": job.render}
    if spec.kind == "dt":
        record["target_return"] = target_return
        record["drift_threshold"] = spec.drift_threshold or 0.0
    if job.video_path:
        write_video(frames, job.video_path)
        record["video"] = job.video_path
    if job.record_path:
        write_json_atomic(job.record_path, record)
    return record


# ----------------------------------------------------------------------------------------------
# Files.

write_json_atomic = fileio.write_json


def write_video(frames, path) -> None:
    """frames: uint8 [H, W, 3] each, at the game's 10 steps/s -> .gif (imageio) or .mp4
    (the system's ffmpeg, H.264); written under a temporary name, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = np.asarray(frames, np.uint8)
    if path.suffix == ".gif":
        import imageio.v3 as iio

        buffer = io.BytesIO()
        iio.imwrite(buffer, frames, extension=".gif", duration=100, loop=0)
        fileio.write_bytes(path, buffer.getvalue())
        return
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise FatalEvaluationError("ffmpeg not found for an .mp4 video: install ffmpeg "
                                   "(scripts/setup.sh) or use --video_format=gif")
    height, width = frames.shape[1:3]
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")  # fork + exec
    with fileio.atomic_path(path) as tmp:
        run = subprocess.run(
            [ffmpeg, "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
             "-s", f"{width}x{height}", "-r", "10", "-i", "-", "-c:v", "libx264",
             "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(tmp)],
            input=frames.tobytes(), capture_output=True)
        if run.returncode != 0:
            raise RuntimeError(f"ffmpeg failed: {run.stderr.decode(errors='replace')[-500:]}")


def run_path(out: Path, spec: ControllerSpec, run: int | None) -> Path:
    name = UNPERTURBED if run is None else f"run_{run:04d}"
    return out / RUNS_DIR / spec.dirname / f"{name}.json"


def read_record(path: Path) -> dict | None:
    """A finished run's record, or None if it is missing or unreadable (then it is redone)."""
    try:
        with open(path) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and "steps" in record else None


def remove_partial_files(out: Path) -> list[Path]:
    """Temporary files of interrupted writes (a killed run leaves them)."""
    removed = []
    for directory in (out / RUNS_DIR, out / VIDEOS_DIR):
        if directory.is_dir():
            removed += fileio.remove_temporaries(directory)
    return removed


def check_out_dir(out: Path, protocol: Protocol, specs: list[ControllerSpec]) -> dict:
    """What evaluation.json should hold after this run; refuses a mismatch, writes nothing."""
    record = {"protocol": protocol.to_dict(), "controllers": {}}
    path = out / PROTOCOL_FILE
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError as e:
            raise EvaluationError(f"{path} is not valid JSON ({e}); not touching {out}") from None
        if old.get("protocol") != record["protocol"]:
            old_p, new_p = old.get("protocol", {}), record["protocol"]
            changes = ", ".join(f"{k}: {old_p.get(k, '<absent>')!r} -> {new_p.get(k)!r}"
                                for k in sorted(new_p.keys() | old_p.keys())
                                if old_p.get(k) != new_p.get(k))
            raise EvaluationError(
                f"{out} holds an evaluation with a different protocol ({changes}); rerun with "
                f"that protocol to continue it, or use another --out")
        record["controllers"] = dict(old.get("controllers", {}))
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise EvaluationError(f"--out {out} exists and holds no {PROTOCOL_FILE} (not an "
                              f"evaluation); refusing to write into it: use another --out")
    for spec in specs:
        old_spec = record["controllers"].get(spec.name)
        if old_spec is not None and _same_paths(old_spec) != _same_paths(spec.describe()):
            raise EvaluationError(
                f"controller {spec.name!r} was evaluated in {out} as {old_spec}, now it is "
                f"{spec.describe()}; use another --out, or another name (NAME=<kind>:<workdir>)")
        record["controllers"][spec.name] = spec.describe()
    return record


# ----------------------------------------------------------------------------------------------
# Checks done before anything runs.

def check_track(track: str) -> None:
    """Refuses a track the game does not have, listing the valid ones (from the game's assets:
    no game is started)."""
    from jaxkart import env, game

    try:
        tracks = env.list_tracks()
    except game.GameSetupError as e:
        raise EvaluationError(str(e)) from None
    if track not in tracks:
        raise EvaluationError(f"unknown track {track!r}; valid tracks: {', '.join(tracks)}")


def checkpoint_step(workdir: Path, which: str) -> int | None:
    """The step of a workdir's newest "best" or "latest" checkpoint (None: none saved)."""
    directory = workdir / ("best" if which == "best" else "checkpoints")
    steps = [int(p.name) for p in directory.iterdir() if p.name.isdigit()] \
        if directory.is_dir() else []
    return max(steps) if steps else None


def check_dt(spec: ControllerSpec, protocol: Protocol) -> ControllerSpec:
    """Loads a DT's checkpoint and checks the model runs on it; returns the spec completed
    (image shape, checkpoint step). Raises EvaluationError saying what to do."""
    hint = (f"to fix: train one (python train.py --config configs/full.py --workdir "
            f"{spec.workdir}), point dt:<workdir> at a DT training workdir"
            + (" or try @latest" if spec.which == "best" else ""))
    if not Path(spec.workdir).is_dir():
        raise EvaluationError(f"controller {spec.name!r}: no training workdir {spec.workdir}; "
                              f"{hint}")
    try:
        from jaxkart import checkpoints
    except ImportError as e:
        raise EvaluationError(f"controller {spec.name!r}: DT controllers need "
                              f"jaxkart.checkpoints ({e})") from None
    try:
        config, variables = checkpoints.load_for_inference(spec.workdir, spec.which)
    except checkpoints.CheckpointError as e:
        raise EvaluationError(f"controller {spec.name!r}: {str(e).rstrip('?.')}; {hint}"
                              ) from None
    task = config.get("task", "dt")
    if task != "dt":
        raise EvaluationError(f"controller {spec.name!r}: {spec.workdir} holds a {task!r} "
                              f"model, not a Decision Transformer; {hint}")
    _check_finite(spec, variables, hint)
    model_config = config.model
    if int(model_config.max_timestep) < protocol.max_steps:
        raise EvaluationError(
            f"controller {spec.name!r}: the model's max_timestep {model_config.max_timestep} "
            f"is below --max_steps {protocol.max_steps}; evaluate with a shorter time limit")
    try:
        _check_model_runs(model_config, variables)
    except Exception as e:  # noqa: BLE001 - flax raises many kinds; report one line
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
        raise EvaluationError(f"controller {spec.name!r}: the checkpoint in {spec.workdir} "
                              f"does not fit its model ({first}); {hint}") from None
    return replace(spec, image_shape=tuple(int(x) for x in model_config.image_shape),
                   checkpoint_step=checkpoint_step(Path(spec.workdir), spec.which))


def check_planner(spec: ControllerSpec, protocol: Protocol) -> ControllerSpec:
    """Loads a planner's checkpoint and checks the model runs on it; returns the spec completed
    (image shape, checkpoint step). Raises EvaluationError saying what to do."""
    del protocol  # the planner has no time limit of its own
    hint = (f"to fix: train one (python train.py --config configs/planner.py --workdir "
            f"{spec.workdir}), point planner:<workdir> at a planner training workdir"
            + (" or try @latest" if spec.which == "best" else ""))
    if not Path(spec.workdir).is_dir():
        raise EvaluationError(f"controller {spec.name!r}: no training workdir {spec.workdir}; "
                              f"{hint}")
    try:
        from jaxkart import checkpoints, planner
    except ImportError as e:
        raise EvaluationError(f"controller {spec.name!r}: planner controllers need JAX "
                              f"({e})") from None
    try:
        config, variables = checkpoints.load_for_inference(spec.workdir, spec.which)
    except checkpoints.CheckpointError as e:
        raise EvaluationError(f"controller {spec.name!r}: {str(e).rstrip('?.')}; {hint}"
                              ) from None
    task = config.get("task", "dt")
    if task != "planner":
        raise EvaluationError(f"controller {spec.name!r}: {spec.workdir} holds a {task!r} "
                              f"model, not an aim-point planner; {hint}")
    _check_finite(spec, variables, hint)
    model_config = config.model
    try:
        import jax

        images = jax.numpy.zeros((1, *model_config.image_shape), jax.numpy.uint8)
        jax.eval_shape(lambda v: planner.predict_aim(v, images, config=model_config),
                       variables)
    except Exception as e:  # noqa: BLE001 - flax raises many kinds; report one line
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
        raise EvaluationError(f"controller {spec.name!r}: the checkpoint in {spec.workdir} "
                              f"does not fit its model ({first}); {hint}") from None
    return replace(spec, image_shape=tuple(int(x) for x in model_config.image_shape),
                   checkpoint_step=checkpoint_step(Path(spec.workdir), spec.which))


def _check_finite(spec: ControllerSpec, variables, hint: str) -> None:
    """Refuses a checkpoint holding NaN or inf parameters (a run that diverged)."""
    from jaxkart import checkpoints

    bad, total = checkpoints.nonfinite_leaves(variables)
    if bad:
        raise EvaluationError(
            f"controller {spec.name!r}: the {spec.which} checkpoint in {spec.workdir} holds "
            f"non-finite parameters ({len(bad)} of {total} arrays, e.g. {bad[0]}): its training "
            f"diverged; {hint}")


def _check_model_runs(model_config, variables) -> None:
    """Traces (does not compile) the model on a one-step batch with images, as the policy."""
    import jax

    from jaxkart import models

    batch = models.dummy_batch(model_config, 1, 1)
    batch.pop("image_embeddings", None)
    batch["images"] = jax.numpy.zeros((1, 1, *model_config.image_shape), jax.numpy.uint8)
    model = models.DecisionTransformer(model_config)
    jax.eval_shape(lambda v: model.apply(v, batch, train=False), variables)


# ----------------------------------------------------------------------------------------------
# Statistics, tables, plots.

def describe(values) -> dict:
    """mean, median, std (population, ddof 0), max, min, range of a list of numbers."""
    x = np.asarray(list(values), np.float64)
    if x.size == 0:
        return {k: None for k in STAT_NAMES}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "std": float(x.std()),
            "max": float(x.max()), "min": float(x.min()), "range": float(x.max() - x.min())}


def summarize(run_records) -> list[dict]:
    """Run records -> one row per controller (in order of first appearance)::

        {"controller", "kind", "runs", "steps": describe(...), "return": describe(...),
         "finish_rate", "mean_rescues", "perturbed_runs", "target_return", "drift_share"}

    drift_share: the steps driven with drift on over all steps of the controller's runs (None
    for the game AI, whose actions are not seen, or if a run's record predates the count).
    """
    by_controller: dict[str, list[dict]] = {}
    for record in run_records:
        by_controller.setdefault(record["controller"], []).append(record)
    rows = []
    for name, records in by_controller.items():
        rows.append({
            "controller": name, "kind": records[0].get("kind"), "runs": len(records),
            "steps": describe(r["steps"] for r in records),
            "return": describe(r["return"] for r in records),
            "finish_rate": float(np.mean([bool(r["finished"]) for r in records])),
            "mean_rescues": float(np.mean([r["rescues"] for r in records])),
            "perturbed_runs": int(sum(bool(r.get("perturbed")) for r in records)),
            "target_return": records[0].get("target_return"),
            "drift_share": _drift_share(records),
        })
    return rows


def _drift_share(records) -> float | None:
    counts = [r.get("drift_steps") for r in records]
    if any(c is None for c in counts):
        return None
    return float(sum(counts) / max(1, sum(r["steps"] for r in records)))


# The references of the paired comparison: the coaches, whose runs are perturbed like a DT's.
PAIRED_REFERENCES = ("coach", "coach_drift")


def sign_test_p(wins: int, losses: int) -> float:
    """Two-sided exact sign test (ties dropped): P(a split at least this uneven | p = 1/2)."""
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(wins, losses) + 1))
    return min(1.0, 2.0 * tail / 2.0 ** n)


def paired(run_records, references=PAIRED_REFERENCES) -> list[dict]:
    """Each controller against each reference present, run by run (same seed and perturbation)::

        {"controller", "reference", "pairs", "faster", "tied", "slower",
         "median_difference", "mean_difference", "sign_test_p"}

    difference = the controller's steps - the reference's on the same run. A reference is a
    built-in coach (its kind is its name); only runs that both played perturbed (or both not)
    with the same seed pair up, so the unperturbable game AI pairs with nothing.
    """
    by_controller: dict[str, dict[int, dict]] = {}
    for record in run_records:
        by_controller.setdefault(record["controller"], {})[record["run"]] = record
    rows = []
    for reference in references:
        ref_runs = by_controller.get(reference)
        if ref_runs is None or next(iter(ref_runs.values())).get("kind") != reference:
            continue
        for name, runs in by_controller.items():
            if name == reference:
                continue
            diffs = [runs[r]["steps"] - ref["steps"] for r, ref in ref_runs.items()
                     if r in runs and runs[r].get("seed") == ref.get("seed")
                     and bool(runs[r].get("perturbed")) == bool(ref.get("perturbed"))]
            if not diffs:
                continue
            faster, slower = sum(d < 0 for d in diffs), sum(d > 0 for d in diffs)
            rows.append({"controller": name, "reference": reference, "pairs": len(diffs),
                         "faster": faster, "tied": len(diffs) - faster - slower,
                         "slower": slower, "median_difference": float(np.median(diffs)),
                         "mean_difference": float(np.mean(diffs)),
                         "sign_test_p": sign_test_p(faster, slower)})
    return rows


def _fmt(value, digits=2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return f"{value:.{digits}f}"


def protocol_lines(protocol: Protocol, runs: int) -> list[str]:
    lines = [f"Track {protocol.track}, {protocol.laps} lap(s), difficulty "
             f"{protocol.difficulty}; {runs} runs per controller, run r uses seed "
             f"{protocol.base_seed} + r; time limit {protocol.max_steps} steps (a run that does "
             f"not finish counts {protocol.max_steps}); DT target return "
             f"{_fmt(float(protocol.target_return))}, lowered by each reward."]
    if protocol.perturb:
        lines.append(f"Start perturbation ON: after the countdown, 1-"
                     f"{protocol.perturb_max_steps} steps (drawn from the run's seed) of random "
                     f"steering at full acceleration, the same for every controller, counted "
                     f"in the steps. The game AI cannot be given actions (pystk2), so its runs "
                     f"are not perturbed; they differ by the race seed.")
    else:
        lines.append("Start perturbation OFF: a deterministic controller drives the same lap "
                     "in every run.")
    return lines


def markdown_tables(rows: list[dict], unperturbed: list[dict], protocol: Protocol,
                    runs: int, pairs: list[dict] | None = None) -> str:
    """The results as Markdown: steps (Table 7), returns, each controller against the coaches
    run by run (`paired`), and the unperturbed lap."""
    out = [f"# Evaluation on {protocol.track}", ""]
    out += [f"{line}  " for line in protocol_lines(protocol, runs)] + [""]
    out += ["## Steps (Table 7)", "",
            "| Controller | Runs | Mean | Median | Std | Max | Min | Range | Finish rate "
            "| Mean rescues | Drift share |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        s = row["steps"]
        out.append(f"| {row['controller']} | {row['runs']} | "
                   + " | ".join(_fmt(s[k]) for k in STAT_NAMES)
                   + f" | {row['finish_rate']:.2f} | {row['mean_rescues']:.2f} | "
                   + f"{_fmt(row.get('drift_share'), 3)} |")
    own = [f"{row['controller']} {_fmt(float(row['target_return']))}" for row in rows
           if row.get("target_return") is not None
           and float(row["target_return"]) != float(protocol.target_return)]
    if own:
        out += ["", "Target returns other than the protocol's: " + ", ".join(own) + "."]
    out += ["", "## Returns", "",
            "| Controller | Mean | Median | Std | Max | Min | Range |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        r = row["return"]
        out.append(f"| {row['controller']} | " + " | ".join(_fmt(r[k]) for k in STAT_NAMES)
                   + " |")
    if pairs:
        out += ["", "## Paired with the coaches (same seed and start perturbation)", "",
                "Steps of the controller minus the coach's on the same run. Faster / tied / "
                "slower count runs; p: two-sided exact sign test over the untied runs.", "",
                "| Controller | Reference | Runs | Faster | Tied | Slower | Median difference "
                "| Mean difference | p |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for pair in pairs:
            out.append(f"| {pair['controller']} | {pair['reference']} | {pair['pairs']} | "
                       f"{pair['faster']} | {pair['tied']} | {pair['slower']} | "
                       f"{_fmt(pair['median_difference'], 1)} | "
                       f"{_fmt(pair['mean_difference'], 2)} | {pair['sign_test_p']:.3g} |")
    title = (f"## Unperturbed lap (seed {protocol.base_seed}, no perturbation)"
             + ("" if protocol.perturb else ": run 0 above"))
    out += ["", title, "", "| Controller | Steps | Return | Finished | Rescues |",
            "| --- | --- | --- | --- | --- |"]
    for record in unperturbed:
        out.append(f"| {record['controller']} | {record['steps']} | {record['return']:.2f} | "
                   f"{'yes' if record['finished'] else 'no'} | {record['rescues']} |")
    return "\n".join(out) + "\n"


def write_markdown(path, rows, unperturbed, protocol: Protocol, runs: int,
                   pairs: list[dict] | None = None) -> str:
    text = markdown_tables(rows, unperturbed, protocol, runs, pairs)
    fileio.write_bytes(path, text.encode())
    return text


def plot_bars(rows: list[dict], key: str, path, ylabel: str, title: str | None = None) -> None:
    """Horizontal bars of the median of `key` ("steps" or "return") per controller, in table
    order, with min/max whiskers and the median written at each bar; dashed lines mark the
    built-in controllers (coach, coach_drift, ai) so every other bar reads against them. The
    axis starts near the smallest minimum, not at 0, so close medians stay apart (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [row["controller"] for row in rows]
    medians = np.array([row[key]["median"] for row in rows], np.float64)
    mins = np.array([row[key]["min"] for row in rows], np.float64)
    maxs = np.array([row[key]["max"] for row in rows], np.float64)
    y = np.arange(len(rows))[::-1]  # the first row on top
    fig, ax = plt.subplots(figsize=(8.0, max(2.5, 0.38 * len(rows) + 1.2)), dpi=110)
    colors = ["tab:gray" if row.get("kind") in BUILTIN_CONTROLLERS else "tab:blue"
              for row in rows]
    span = float(np.nanmax(maxs) - np.nanmin(mins)) or 1.0
    left = float(np.nanmin(mins)) - 0.08 * span
    ax.barh(y, medians - left, left=left, color=colors, alpha=0.85, height=0.7)
    ax.errorbar(medians, y, xerr=[medians - mins, maxs - medians], fmt="none", ecolor="black",
                elinewidth=1.0, capsize=3)
    for yi, value in zip(y, medians, strict=True):
        ax.annotate(_fmt(float(value), 1), (left + 0.01 * span, yi), ha="left", va="center",
                    fontsize=8, color="white", fontweight="bold")
    styles = {"coach": "tab:green", "coach_drift": "tab:olive", "ai": "tab:red"}
    for row, value in zip(rows, medians, strict=True):
        if row["controller"] in styles and row.get("kind") == row["controller"]:
            ax.axvline(value, color=styles[row["controller"]], linestyle="--", linewidth=1.0,
                       label=f"{row['controller']} median {_fmt(float(value), 1)}")
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlim(left, float(np.nanmax(maxs)) + 0.03 * span)
    ax.set_xlabel(ylabel)
    ax.set_title(title or f"median {key} (whiskers: min / max)", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3,
                  frameon=False)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    fileio.write_bytes(path, buffer.getvalue())


CSV_FIELDS = ("controller", "kind", "run", "seed", "perturbed", "perturb_steps",
              "perturb_start", "steps", "return", "finished", "truncated", "rescues",
              "distance", "finish_time", "drift_steps", "checkpoint_step", "wall_s", "steps_per_s",
              "actor_s", "env_s")


def write_runs_csv(path, records) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for record in records:
        writer.writerow(record)
    fileio.write_bytes(path, buffer.getvalue().encode())


def write_results(out, run_records, unperturbed, protocol: Protocol, runs: int,
                  controllers: dict | None = None, videos: dict | None = None) -> dict:
    """Writes runs.csv, summary.json, results.md and the two plots; returns the summary."""
    out = Path(out)
    rows = summarize(run_records)
    pairs = paired(run_records)
    write_runs_csv(out / "runs.csv", list(run_records) + [
        r for r in unperturbed if r.get("run") == UNPERTURBED])
    markdown = write_markdown(out / "results.md", rows, unperturbed, protocol, runs, pairs)
    plot_bars(rows, "steps", out / "median_steps.png", "steps (lower is faster)",
              f"median steps, {runs} runs on {protocol.track} (whiskers: min, max)")
    plot_bars(rows, "return", out / "median_return.png", "return",
              f"median return, {runs} runs on {protocol.track} (whiskers: min, max)")
    summary = {"protocol": protocol.to_dict(), "runs_per_controller": runs,
               "controllers": controllers or {}, "table": rows, "paired": pairs,
               "unperturbed": [{k: r[k] for k in ("controller", "seed", "steps", "return",
                                                  "finished", "rescues")}
                               for r in unperturbed],
               "unperturbed_source": "extra run" if protocol.perturb else "run 0",
               "std": "population (ddof=0)", "videos": videos or {},
               "notes": protocol_lines(protocol, runs), "markdown": markdown}
    write_json_atomic(out / "summary.json", summary)
    return summary


# ----------------------------------------------------------------------------------------------
# The evaluation (main side).

def plan_jobs(out: Path, specs, protocol: Protocol, runs: int, video: str | None) -> list:
    """The episodes still to play: missing runs, the missing unperturbed lap, videos."""
    jobs = []
    for spec in specs:
        for run in range(runs):
            path = run_path(out, spec, run)
            video_path = (out / VIDEOS_DIR / f"{spec.dirname}.{video}"
                          if video and run == 0 else None)
            want_video = video_path is not None and not video_path.exists()
            if read_record(path) is None:
                # A DT's run 0 is rendered anyway: its video comes from the same episode.
                combine = want_video and spec.render
                jobs.append(EpisodeJob(spec, run, protocol.base_seed + run, protocol.perturb,
                                       render=spec.render, record_path=str(path),
                                       video_path=str(video_path) if combine else None))
                want_video = want_video and not combine
            if want_video:  # replays run 0 (the game is deterministic), rendered
                jobs.append(EpisodeJob(spec, run, protocol.base_seed + run, protocol.perturb,
                                       render=True, video_path=str(video_path)))
        if protocol.perturb and read_record(run_path(out, spec, None)) is None:
            jobs.append(EpisodeJob(spec, None, protocol.base_seed, False, render=spec.render,
                                   record_path=str(run_path(out, spec, None))))
    return jobs


def _run_jobs(jobs: list[EpisodeJob], protocol: Protocol, workers_: int, bar) -> list[str]:
    """Plays the jobs in worker processes (jaxkart.workers), one pool per (render, image size);
    retries a job whose game crashed. Returns the labels of jobs that failed."""
    # Spawned workers exec a fresh interpreter: JAX's fork warning (a DT was checked here) does
    # not apply.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    # Workers run the policy single-threaded next to their game (spawned children read XLA_FLAGS
    # when they start JAX).
    from jaxkart.policy import with_policy_xla_flags

    os.environ["XLA_FLAGS"] = with_policy_xla_flags(os.environ.get("XLA_FLAGS"))
    groups: dict[tuple, list[EpisodeJob]] = {}
    for job in jobs:
        # Every race depends on its seed alone (the game's rand() is seeded per race), so
        # workers run many episodes each, in any order.
        shape = job.controller.image_shape if job.render else IMAGE_SHAPE
        groups.setdefault((job.render, tuple(shape)), []).append(job)
    failed = []
    for (render, shape), group in sorted(groups.items(), key=lambda kv: kv[0]):
        try:
            failed += workers.run_tasks(
                run_job, group, [job.label for job in group], workers=workers_,
                initializer=_worker_init, initargs=(protocol, render, shape),
                bar=bar, on_error=bar.write,
                on_result=lambda job, record: bar.write(_run_line(job, record)))
        except FatalEvaluationError as e:
            raise EvaluationError(str(e)) from None
    return failed


def _run_line(job: EpisodeJob, record: dict) -> str:
    what = "video " if job.record_path is None else ""
    perturbed = (f", perturbed {record['perturb_steps']} steps from step "
                 f"{record['perturb_start']}" if record["perturb_steps"] else "")
    return (f"  {what}{job.label} (seed {job.seed}{perturbed}): {record['steps']} steps, "
            f"return {record['return']:.1f}, finished={record['finished']}, "
            f"rescues={record['rescues']}, {record['wall_s']:.1f} s")


def evaluate(controllers, out, *, runs: int = 20, track: str = "lighthouse",
             max_steps: int = 850, target_return: float = 500.0, perturb: bool = True,
             perturb_max_steps: int = 15, base_seed: int = 1234, laps: int = 1,
             difficulty: int = 0, workers: int = 0, video: str | None = None,
             quiet: bool = False) -> dict:
    """Evaluates `controllers` (strings as on the command line, or ControllerSpecs) on the
    protocol and writes the results to `out`; returns the summary (see `write_results`).

    Resumable: finished runs in `out` are kept and not rerun. Raises EvaluationError (nothing
    written) for an unknown controller or track, a bad checkpoint, or a different protocol.
    video: None, "mp4" or "gif" (run 0 of each controller).
    """
    from tqdm import tqdm

    if runs < 1:
        raise EvaluationError(f"--runs must be at least 1, not {runs}")
    if max_steps < 1 or perturb_max_steps < 1:
        raise EvaluationError("--max_steps and --perturb_max_steps must be at least 1")
    if video not in (None, "mp4", "gif"):
        raise EvaluationError(f"video format must be mp4 or gif, not {video!r}")
    if int(laps) < 1:
        raise EvaluationError(f"--laps must be at least 1, not {laps}")
    if int(difficulty) not in DIFFICULTIES:
        raise EvaluationError(f"--difficulty must be one of {', '.join(map(str, DIFFICULTIES))} "
                              f"(the game's race difficulties), not {difficulty}")
    if int(workers) < 0:
        raise EvaluationError(f"--workers must be 0 (one per core) or more, not {workers}")
    if int(base_seed) < 0:
        raise EvaluationError(f"--base_seed must be 0 or more, not {base_seed}")
    if not math.isfinite(float(target_return)):
        raise EvaluationError(f"--target_return must be a finite number, not {target_return}")
    protocol = Protocol(track=track, laps=int(laps), difficulty=int(difficulty),
                        max_steps=int(max_steps), target_return=float(target_return),
                        perturb=bool(perturb), perturb_max_steps=int(perturb_max_steps),
                        base_seed=int(base_seed))
    out = Path(out)
    specs = parse_controllers(controllers)
    check_track(track)
    checks = {"dt": check_dt, "planner": check_planner}
    specs = [checks[s.kind](s, protocol) if s.kind in checks else s for s in specs]
    record = check_out_dir(out, protocol, specs)

    # --- everything checked: from here on the output directory is written ---------------------
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / PROTOCOL_FILE, record)
    removed = remove_partial_files(out)
    jobs = plan_jobs(out, specs, protocol, runs, video)
    total = len(specs) * (runs + (1 if protocol.perturb else 0))
    extra = sum(job.record_path is None for job in jobs)
    workers = int(workers) or os.cpu_count() or 1
    log = (lambda *a: None) if quiet else (lambda msg: print(msg, flush=True))
    log(f"evaluate: {len(specs)} controller(s) x {runs} runs"
        + (" + the unperturbed lap" if protocol.perturb else "") + f" in {out}: "
        f"{total - (len(jobs) - extra)} done, {len(jobs) - extra} to run"
        + (f" (+{extra} video replays)" if extra else "")
        + f" on up to {workers} worker(s)" + (f"; removed {len(removed)} partial files"
                                              if removed else ""))
    start = time.monotonic()
    bar = tqdm(total=total + extra, initial=total - (len(jobs) - extra), unit="run",
               dynamic_ncols=True, disable=True if quiet else None, file=sys.stderr)
    try:
        failed = _run_jobs(jobs, protocol, workers, bar) if jobs else []
    except KeyboardInterrupt:
        bar.close()
        print("evaluate: interrupted; finished runs are kept: rerun the same command to "
              "continue", file=sys.stderr, flush=True)
        os._exit(130)  # the workers die with this process (parent-death signal)
    finally:
        bar.close()
    if failed:
        raise EvaluationError(f"{', '.join(failed)} failed {MAX_ATTEMPTS} times; see the "
                              "messages above, then rerun the same command")

    # --- the summary, from every finished run ---------------------------------------------------
    records, unperturbed, videos = [], [], {}
    for spec in specs:
        records += [read_record(run_path(out, spec, run)) for run in range(runs)]
        unperturbed.append(read_record(run_path(out, spec, None if protocol.perturb else 0)))
        video_path = out / VIDEOS_DIR / f"{spec.dirname}.{video}" if video else None
        if video_path is not None and video_path.exists():
            videos[spec.name] = str(video_path)
    if any(r is None for r in records + unperturbed):
        raise EvaluationError(f"some runs are missing in {out}; rerun the same command")
    summary = write_results(out, records, unperturbed, protocol, runs,
                            controllers={s.name: s.describe() for s in specs}, videos=videos)
    summary["seconds"] = round(time.monotonic() - start, 1)
    log("")
    log(summary["markdown"])
    log(f"evaluate: wrote {out / 'results.md'}, runs.csv, summary.json, median_steps.png, "
        f"median_return.png" + (f", {len(videos)} video(s)" if videos else "")
        + f" ({summary['seconds']} s)")
    return summary
