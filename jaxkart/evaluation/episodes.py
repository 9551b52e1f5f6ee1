"""The evaluation's episodes: the output directory's run records and the loop that plays the
missing ones.

    evaluation.json           the protocol and the controllers' specs (a rerun must match)
    runs/<controller>/run_0000.json, ..., unperturbed.json   one finished run each (atomic)
    videos/<controller>.mp4   with a video format: run 0 of each controller

Each episode runs in a worker process (jaxkart.workers, one game per process) through
jaxkart.rollout.run_episode. A worker reuses its game for many episodes, in any order: every
race depends on its seed alone (the game's rand() is seeded per race), the game AI's too.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxkart import determinism, fileio, workers
from jaxkart.evaluation.protocol import (
    IMAGE_SHAPE,
    UNPERTURBED,
    ControllerSpec,
    EvaluationError,
    Protocol,
    perturbation,
)

PROTOCOL_FILE = "evaluation.json"
RUNS_DIR = "runs"
VIDEOS_DIR = "videos"


# ----------------------------------------------------------------------------------------------
# One episode (worker side).

def make_actor(spec: ControllerSpec, protocol: Protocol):
    """The actor (jaxkart.actors) that drives `spec`'s episodes."""
    from jaxkart import actors

    if spec.kind == "coach":
        return actors.CoachActor(drift=False)
    if spec.kind == "coach_drift":
        return actors.CoachActor(drift=True)
    if spec.kind == "coach_macro":
        return actors.CoachActor(drift=True, drift_hold=spec.hold_steps,
                                 drift_hold_min=spec.hold_steps,
                                 drift_cooldown=spec.cooldown_steps)
    if spec.kind == "ai":
        return actors.GameAIActor(difficulty=protocol.difficulty)
    if spec.kind == "dt":
        from jaxkart import checkpoints, policy  # lazily: only DT workers need JAX

        config, variables = checkpoints.load_for_inference(spec.workdir, spec.which)
        pol = policy.make_policy_fn(config, variables,
                                    target_return=spec.effective_target_return(protocol),
                                    max_steps=protocol.max_steps,
                                    drift_threshold=spec.drift_threshold or 0.0,
                                    drift_sample=spec.drift_sample,
                                    drift_band=spec.drift_band,
                                    acceleration_threshold=spec.acceleration_threshold)
        hold = (spec.hold_steps, spec.cooldown_steps) if spec.hold_steps else None
        return actors.PolicyActor(pol, {"workdir": spec.workdir}, hold=hold,
                                  drift_from=spec.drift_from)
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
    _WORKER["races"] = _WORKER.get("races", 0) + 1
    steers = (perturbation(job.seed, protocol.perturb_max_steps)
              if job.perturb and spec.perturbable else None)
    frames = [] if job.video_path else None
    target_return = spec.effective_target_return(protocol)
    record = play_episode(env, actor, seed=job.seed, steer_perturbation=steers,
                          target_return=target_return, frames=frames, progress=workers.report)
    record = {"controller": spec.name, "kind": spec.kind,
              "run": UNPERTURBED if job.run is None else job.run,
              "perturbed": bool(job.perturb and spec.perturbable), **record,
              "checkpoint_step": spec.checkpoint_step, "rendered": job.render,
              "machine": determinism.machine()["id"],
              # which process played it, as its how-manieth race (not part of the lap)
              "worker": {"pid": os.getpid(), "race": _WORKER["races"]}}
    if spec.kind == "dt":
        record["target_return"] = target_return
        record["drift_threshold"] = spec.drift_threshold or 0.0
        if spec.drift_sample:
            record["drift_sample"] = True
        if spec.drift_band:
            record["drift_band"] = spec.drift_band
        if "acceleration_threshold" in actor.describe():  # the actor's, from its model config
            record["acceleration_threshold"] = actor.describe()["acceleration_threshold"]
    if spec.hold_steps:  # a DT's drift macro, or coach_macro's
        record.update(hold_steps=spec.hold_steps, cooldown_steps=spec.cooldown_steps,
                      drift_holds=actor.describe()["drift_holds"])
    if job.video_path:
        write_video(frames, job.video_path)
        record["video"] = job.video_path
    if job.record_path:
        fileio.write_json(job.record_path, record)
    return record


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


# ----------------------------------------------------------------------------------------------
# The output directory (main side).

def run_path(out: Path, spec: ControllerSpec, run: int | None) -> Path:
    """Where run `run` of `spec` is recorded (None: the unperturbed lap)."""
    name = UNPERTURBED if run is None else f"run_{run:04d}"
    return out / RUNS_DIR / spec.dirname / f"{name}.json"


def video_path(out: Path, spec: ControllerSpec, video: str) -> Path:
    """Where `spec`'s video in format `video` ("mp4" or "gif") goes."""
    return out / VIDEOS_DIR / f"{spec.dirname}.{video}"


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


def _same_paths(described: dict) -> dict:
    """A controller's description with its workdir resolved (an evaluation recorded with the
    absolute path matches the same workdir named relatively)."""
    if "workdir" not in described:
        return described
    return dict(described, workdir=str(Path(described["workdir"]).absolute().resolve()))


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
        record["machines"] = dict(old.get("machines", {}))
    elif out.exists() and (not out.is_dir() or any(
            not (p.name.startswith(".") and ".tmp" in p.name) for p in out.iterdir())):
        # (a shard starting beside another sees the other's evaluation.json being written)
        raise EvaluationError(f"--out {out} exists and holds no {PROTOCOL_FILE} (not an "
                              f"evaluation); refusing to write into it: use another --out")
    for spec in specs:
        old_spec = record["controllers"].get(spec.name)
        if old_spec is not None and _same_paths(old_spec) != _same_paths(spec.describe()):
            raise EvaluationError(
                f"controller {spec.name!r} was evaluated in {out} as {old_spec}, now it is "
                f"{spec.describe()}; use another --out, or another name (NAME=<kind>:<workdir>)")
        record["controllers"][spec.name] = spec.describe()
    here = determinism.machine()  # what the runs played here depend on (see jaxkart.determinism)
    record.setdefault("machines", {})[here["id"]] = here
    return record


def plan_jobs(out: Path, specs, protocol: Protocol, runs: int, video: str | None) -> list:
    """The episodes still to play: missing runs, the missing unperturbed lap, videos."""
    jobs = []
    for spec in specs:
        for run in range(runs):
            path = run_path(out, spec, run)
            video_file = video_path(out, spec, video) if video and run == 0 else None
            want_video = video_file is not None and not video_file.exists()
            if read_record(path) is None:
                # A DT's run 0 is rendered anyway: its video comes from the same episode.
                combine = want_video and spec.render
                jobs.append(EpisodeJob(spec, run, protocol.base_seed + run, protocol.perturb,
                                       render=spec.render, record_path=str(path),
                                       video_path=str(video_file) if combine else None))
                want_video = want_video and not combine
            if want_video:  # replays run 0 (the game is deterministic), rendered
                jobs.append(EpisodeJob(spec, run, protocol.base_seed + run, protocol.perturb,
                                       render=True, video_path=str(video_file)))
        if protocol.perturb and read_record(run_path(out, spec, None)) is None:
            jobs.append(EpisodeJob(spec, None, protocol.base_seed, False, render=spec.render,
                                   record_path=str(run_path(out, spec, None))))
    return jobs


def run_jobs(jobs: list[EpisodeJob], protocol: Protocol, num_workers: int,
             bar) -> list[str]:
    """Plays the jobs in worker processes (jaxkart.workers), one pool per (render, image size);
    retries a job whose game crashed. Returns the labels of jobs that failed."""
    # Spawned workers exec a fresh interpreter: JAX's fork warning (a DT was checked here) does
    # not apply.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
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
                run_job, group, [job.label for job in group], workers=num_workers,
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
