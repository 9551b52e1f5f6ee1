"""Resumable, parallel collection of episodes from a schedule (coach and game AI) into a store.

    python collect.py --config configs/collect_small.py            # the small default
    python collect.py --config configs/collect_paper.py            # the paper's 150 episodes
    python collect.py --validate data/lighthouse_small             # check a store

The schedule is expanded into a fixed list of episodes (index, controller, drift, noise, seed);
episode i is done when `episode_{i:05d}` exists in the store. Episodes are written atomically
by worker processes (jaxkart.workers: one game each, many episodes each; a race depends on its
seed alone), so a run killed at any moment (the main process or
a worker, even with kill -9) is finished by running the same command again: partial episodes
are removed, finished ones kept, and a crashed game's episode is redone.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from jaxkart import episode_store, fileio, workers

SCHEDULE_FILE = "collection.json"


@dataclass(frozen=True)
class EpisodeSpec:
    """One scheduled episode."""

    index: int
    controller: str  # "coach", "ai" or "learner" (closed loop: a trained model drives)
    drift: bool  # coach: drift allowed (learner: the labelling coach's drift)
    noise_level: float  # coach only: 0, 0.5 (medium) or 1 (high)
    seed: int  # race seed and noise seed
    # Closed-loop episodes only (left out of the schedule record at their defaults):
    learner: str = ""  # "dt:<workdir>" or "planner:<workdir>" (its best checkpoint)
    beta: float = 0.0  # DAgger: each step the coach acts with probability beta, else the learner
    target_return: float | None = None  # dt: its first return-to-go
    perturb_max_steps: int = 0  # a random start perturbation of 1 to this many steps (0: none)
    round: int = 0  # the closed-loop round that collected it (bookkeeping)
    steer_noise: float = 0.0  # exploration: the learner's correlated steer noise, max sigma
    steer_scale_min: float = 1.0  # exploration: the learner's steer times U(this, 1) per episode
    drift_hold: int = 0  # coach only: exploration, its drifts held U{1..this} steps (0: none)
    drift_hold_min: int = 1  # coach only: the shortest hold drawn, U{this..drift_hold}
    drift_cooldown: int = -1  # coach only: a fixed cooldown after each hold (-1: U{0..20})
    drift_sample: bool = False  # dt learner: drift with its predicted probability (seeded)
    drift_band: float = 0.0  # with drift_sample: draw only logits within this of 0 (0: all)
    hold_steps: int = 0  # dt learner: the drift macro, each drift it starts held this long
    cooldown_steps: int = 0  # dt learner, with hold_steps: then no drift for this many steps


CONTROLLERS = ("coach", "ai", "learner")
LEARNER_KINDS = ("dt", "planner")


def expand_schedule(config) -> list[EpisodeSpec]:
    """The schedule's groups, in order, as a flat list of episodes with seeds base_seed + i.

    A group is dict(controller="coach", drift=..., noise_level=..., episodes=N) (optional
    drift_hold=30: exploration of how long the coach holds a drift, controllers.Coach, and
    drift_hold_min=10: the shortest hold drawn, drift_cooldown=6: a fixed cooldown;
    perturb_max_steps=15: the evaluation protocol's random start perturbation, drawn from the
    episode's seed, before the coach takes over),
    dict(controller="ai", episodes=N), or a closed-loop group driven by a trained model:
    dict(controller="learner", learner="planner:<workdir>" or "dt:<workdir>", beta=0.5,
    drift=True, target_returns=[...] (dt: cycled over the group's episodes; or
    target_per_metre=[...]: each times the race's length, read from the game),
    perturb_max_steps=15, round=1, steer_noise=0.3 and steer_scale_min=0.4 (optional
    exploration: the learner's correlated steer noise, and its steer scaled by U(0.4, 1) per
    episode; drift_sample=True: a DT drifts with its predicted probability, the Online DT's
    stochastic rollouts, and drift_band=B draws only the decisions whose logit is within B of
    0, the others taken as the DT would; hold_steps=H, cooldown_steps=C: a DT's drift macro, each drift it
    starts held H steps then none for C, controllers.DriftHold), episodes=N). Every step of a
    learner episode stores the coach's action as a label ("expert_actions") and whether the
    coach acted ("expert_acted").
    """
    specs, length = [], None
    for group in config.schedule:
        controller = group["controller"]
        if controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r} in the schedule; "
                             f"use one of {', '.join(CONTROLLERS)}")
        extra = {}
        if controller == "learner":
            learner = str(group.get("learner", ""))
            kind, _, workdir = learner.partition(":")
            if kind not in LEARNER_KINDS or not workdir:
                raise ValueError(f"a learner group needs learner='dt:<workdir>' or "
                                 f"'planner:<workdir>', not {learner!r}")
            beta = float(group.get("beta", 0.0))
            if not 0.0 <= beta <= 1.0:
                raise ValueError(f"beta must be in [0, 1], not {beta}")
            if group.get("target_returns") and group.get("target_per_metre"):
                raise ValueError(f"a learner group ({learner}) takes target_returns or "
                                 f"target_per_metre, not both")
            if kind == "dt" and not (group.get("target_returns") or group.get("target_per_metre")):
                raise ValueError(f"a DT learner group ({learner}) needs target_returns=[...] or "
                                 f"target_per_metre=[...]")
            extra = dict(learner=learner, beta=beta,
                         perturb_max_steps=int(group.get("perturb_max_steps", 0)),
                         round=int(group.get("round", 0)),
                         steer_noise=float(group.get("steer_noise", 0.0)),
                         steer_scale_min=float(group.get("steer_scale_min", 1.0)),
                         drift_sample=bool(group.get("drift_sample", False)),
                         drift_band=float(group.get("drift_band", 0.0)),
                         hold_steps=int(group.get("hold_steps", 0)),
                         cooldown_steps=int(group.get("cooldown_steps", 0)))
            if (extra["drift_sample"] or extra["hold_steps"]) and kind != "dt":
                raise ValueError(f"drift_sample and hold_steps apply to dt: learners, not "
                                 f"{learner!r}")
            if extra["drift_band"] < 0 or (extra["drift_band"] and not extra["drift_sample"]):
                raise ValueError(f"drift_band must be >= 0 and needs drift_sample=True, not "
                                 f"{extra['drift_band']} (drift_sample="
                                 f"{extra['drift_sample']})")
            if extra["hold_steps"] < 0 or extra["cooldown_steps"] < 0 or (
                    extra["cooldown_steps"] and not extra["hold_steps"]):
                raise ValueError(f"hold_steps and cooldown_steps must be >= 0, and a cooldown "
                                 f"needs hold_steps >= 1 (not {extra['hold_steps']} and "
                                 f"{extra['cooldown_steps']})")
            if extra["steer_noise"] < 0:
                raise ValueError(f"steer_noise must be >= 0, not {extra['steer_noise']}")
            if not 0.0 < extra["steer_scale_min"] <= 1.0:
                raise ValueError(f"steer_scale_min must be in (0, 1], not "
                                 f"{extra['steer_scale_min']}")
        if int(group.get("drift_hold", 0)):
            if controller != "coach" or not group.get("drift", True):
                raise ValueError("drift_hold=N applies to coach groups with drift=True only")
            if int(group["drift_hold"]) < 0:
                raise ValueError(f"drift_hold must be >= 0, not {group['drift_hold']}")
            extra["drift_hold"] = int(group["drift_hold"])
            extra["drift_hold_min"] = int(group.get("drift_hold_min", 1))
            if not 1 <= extra["drift_hold_min"] <= extra["drift_hold"]:
                raise ValueError(f"drift_hold_min must be in [1, drift_hold="
                                 f"{extra['drift_hold']}], not {extra['drift_hold_min']}")
            extra["drift_cooldown"] = int(group.get("drift_cooldown", -1))
            if extra["drift_cooldown"] < -1:
                raise ValueError(f"drift_cooldown must be >= 0 (or -1: drawn) in a drift_hold "
                                 f"group, not {extra['drift_cooldown']}")
        elif "drift_hold_min" in group or "drift_cooldown" in group:
            raise ValueError("drift_hold_min and drift_cooldown apply to coach groups with "
                             "drift_hold=N only")
        if controller == "coach" and "perturb_max_steps" in group:
            extra["perturb_max_steps"] = int(group["perturb_max_steps"])
            if extra["perturb_max_steps"] < 0:
                raise ValueError(f"perturb_max_steps must be >= 0 (0: no start perturbation), "
                                 f"not {extra['perturb_max_steps']}")
        elif controller == "ai" and "perturb_max_steps" in group:
            raise ValueError("perturb_max_steps applies to coach and learner groups: the game's "
                             "AI takes no action, so it cannot be perturbed")
        targets = list(group.get("target_returns", [])) or [None]
        if group.get("target_per_metre"):
            length = track_length(config.track) if length is None else length
            targets = [round(float(k) * length * int(config.laps), 1)
                       for k in group["target_per_metre"]]
        for i in range(int(group["episodes"])):
            index = len(specs)
            target = targets[i % len(targets)]
            specs.append(EpisodeSpec(index=index, controller=controller,
                                     drift=bool(group.get("drift", True)),
                                     noise_level=float(group.get("noise_level", 0.0)),
                                     seed=int(config.base_seed) + index,
                                     target_return=None if target is None else float(target),
                                     **extra))
    return specs


_SPEC_DEFAULTS = {f: EpisodeSpec.__dataclass_fields__[f].default
                  for f in ("learner", "beta", "target_return", "perturb_max_steps", "round",
                            "steer_noise", "steer_scale_min", "drift_hold", "drift_hold_min",
                            "drift_cooldown", "drift_sample", "drift_band", "hold_steps",
                            "cooldown_steps")}


def spec_record(spec: EpisodeSpec) -> dict:
    """The schedule record of an episode: the closed-loop fields only where they are set (so a
    store collected before they existed still matches its schedule)."""
    return {k: v for k, v in asdict(spec).items()
            if k not in _SPEC_DEFAULTS or v != _SPEC_DEFAULTS[k]}


def _race_settings(config) -> dict:
    return dict(track=config.track, laps=int(config.laps), max_steps=int(config.max_steps),
                render=bool(config.render), difficulty=int(config.difficulty))


# --- worker side -----------------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(settings: dict) -> None:
    import warnings

    # A learner's worker runs JAX; Xvfb's start (fork + exec) then warns for nothing.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    _WORKER.update(settings=settings, envs={})


def _worker_env(env_controller: str):
    """This process's environment for "agent" or "ai" (one game per process, reused)."""
    from jaxkart.env import SuperTuxKartEnv

    envs = _WORKER["envs"]
    if env_controller not in envs:
        envs[env_controller] = SuperTuxKartEnv(controller=env_controller, **_WORKER["settings"])
    return envs[env_controller]


def make_actor(spec: EpisodeSpec, difficulty: int):
    """The actor of a scheduled episode: the coach (drift, noise), the game AI, or a trained
    learner mixed with the coach (DAgger's beta), the coach's actions recorded as labels."""
    from jaxkart import actors

    if spec.controller == "ai":
        return actors.GameAIActor(difficulty=difficulty)
    if spec.controller == "coach":
        return actors.CoachActor(drift=spec.drift, noise_level=spec.noise_level,
                                 drift_hold=spec.drift_hold,
                                 drift_hold_min=spec.drift_hold_min,
                                 drift_cooldown=(None if spec.drift_cooldown < 0
                                                 else spec.drift_cooldown))
    coach = actors.CoachActor(drift=spec.drift, noise_level=spec.noise_level)
    learner = _learner(spec.learner, spec.drift_sample, (spec.hold_steps, spec.cooldown_steps),
                       spec.drift_band)
    if spec.steer_noise > 0 or spec.steer_scale_min < 1:
        learner = actors.ExplorationActor(learner, spec.steer_noise,
                                          min_scale=spec.steer_scale_min)
    return actors.MixtureActor(coach, learner, beta=spec.beta)


def _learner(learner: str, drift_sample: bool = False, hold: tuple[int, int] = (0, 0),
             drift_band: float = 0.0):
    """The actor of "dt:<workdir>" or "planner:<workdir>", loaded once per worker process
    (hold: a DT's drift macro, (0, 0): none; drift_band: policy.make_policy_fn's)."""
    cache = _WORKER.setdefault("learners", {})
    key = (learner, drift_sample, tuple(hold), float(drift_band))
    if key not in cache:
        from jaxkart import actors, checkpoints, workers

        kind, _, workdir = learner.partition(":")
        try:
            config, variables = checkpoints.load_for_inference(workdir, "best")
        except Exception as e:  # noqa: BLE001 (a missing or incompatible checkpoint)
            raise workers.FatalTaskError(f"learner {learner}: {e}") from None
        from jaxkart.evaluation.checks import checkpoint_step

        step = checkpoint_step(Path(workdir), "best")
        if kind == "dt":
            from jaxkart import policy

            pol = policy.make_policy_fn(config, variables, target_return=0.0,
                                        max_steps=int(_WORKER["settings"]["max_steps"]),
                                        drift_sample=drift_sample, drift_band=drift_band)
            described = {"workdir": workdir, "step": step}
            if drift_sample:
                described["drift_sample"] = True
            if drift_band:
                described["drift_band"] = float(drift_band)
            cache[key] = actors.PolicyActor(pol, described, hold=hold if hold[0] else None)
        else:
            from jaxkart import planner

            cache[key] = actors.PlannerActor(
                planner.make_planner_fn(config, variables), {"workdir": workdir, "step": step})
    return cache[key]


def episode_meta(actor, result, spec: EpisodeSpec, settings: dict) -> dict:
    """The meta.json of a recorded episode (rollout.EpisodeResult) in the store's layout."""
    record = result.record
    description = actor.describe()
    if description.get("controller") == "mixture":  # flat keys for filters and statistics
        expert = description.pop("expert")
        description.update(drift=expert["drift"], noise_level=expert["noise_level"],
                           learner=spec.learner, round=spec.round,
                           learner_checkpoint=description.pop("learner"),
                           expert_share=float(np.mean(result.arrays["expert_acted"])))
        if spec.target_return is not None:
            description["target_return"] = spec.target_return
        description["perturb_steps"] = record["perturb_steps"]
    elif spec.perturb_max_steps > 0:
        description["perturb_steps"] = record["perturb_steps"]
    meta = dict(description, seed=spec.seed, index=spec.index, **settings,
                finished=record["finished"], rescues=record["rescues"],
                distance=record["distance"], finish_time=record["finish_time"],
                truncated=record["truncated"])
    meta["return"] = float(np.sum(result.arrays["rewards"].astype(np.float64)))
    return meta


def run_episode(spec: EpisodeSpec, store_dir: str) -> dict:
    """Plays one scheduled episode and writes it to the store; returns its metadata."""
    from jaxkart import rollout, workers
    from jaxkart.evaluation.protocol import perturbation

    settings = _WORKER["settings"]
    actor = make_actor(spec, settings["difficulty"])
    env = _worker_env(actor.env_controller)
    steers = (perturbation(spec.seed, spec.perturb_max_steps)
              if spec.perturb_max_steps > 0 else None)
    result = rollout.run_episode(env, actor, seed=spec.seed, target_return=spec.target_return,
                                 steer_perturbation=steers, record=True,
                                 progress=workers.report)
    meta = episode_meta(actor, result, spec, settings)
    name = episode_store.episode_name(spec.index)
    try:
        episode_store.write_episode(store_dir, name, result.arrays, meta)
    except FileExistsError:
        pass  # finished meanwhile by another run: keep that one
    meta["steps"] = result.record["steps"]
    return meta


# --- main side -------------------------------------------------------------------------------


DIFFICULTIES = (0, 1, 2)  # the race difficulties the game takes (jaxkart.env)


def _check_config(config) -> list[EpisodeSpec]:
    """Refuses (ValueError, one line naming the field) a config that cannot be collected;
    returns its schedule. Reads the track list from the game's assets, starts no game."""
    from jaxkart import env

    def integer(name, low):
        value = config.get(name)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"config.{name} must be an integer >= {low}, not {value!r}")

    store = config.get("store")
    if not isinstance(store, str) or not store.strip():
        raise ValueError(f"config.store must be the store directory, not {store!r}: set "
                         f"--config.store=PATH")
    if Path(store).exists() and not Path(store).is_dir():
        raise ValueError(f"--config.store {store} is a file, not a store directory; give "
                         f"a directory (created if missing)")
    for name, low in (("laps", 1), ("max_steps", 1), ("workers", 0), ("base_seed", 0)):
        integer(name, low)
    if config.get("difficulty") not in DIFFICULTIES or isinstance(config.difficulty, bool):
        raise ValueError(f"config.difficulty must be one of "
                         f"{', '.join(map(str, DIFFICULTIES))}, not {config.get('difficulty')!r}")
    if not isinstance(config.get("render"), bool):
        raise ValueError(f"config.render must be True or False, not {config.get('render')!r}")
    tracks = env.list_tracks()
    if config.get("track") not in tracks:
        raise ValueError(f"unknown track {config.get('track')!r} (config.track); valid tracks: "
                         f"{', '.join(tracks)}")
    try:
        specs = expand_schedule(config)
    except (KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"config.schedule: every group needs controller=... and episodes=N "
                         f"({type(e).__name__}: {e})") from None
    if not specs:
        raise ValueError("config.schedule holds no episodes: give groups with episodes=N > 0")
    return specs


def _episode_mismatch(meta: dict, spec: EpisodeSpec | None, race: dict) -> str | None:
    """How a stored episode's meta.json differs from the scheduled episode (None: it matches)."""
    if spec is None:
        return "it is not in the schedule"
    expected = {"index": spec.index, "seed": spec.seed, **race}
    if spec.controller in ("coach", "ai"):
        expected["controller"] = spec.controller
    if spec.controller == "coach":
        expected.update(drift=spec.drift, noise_level=spec.noise_level)
        if spec.drift_hold:
            expected["drift_hold"] = spec.drift_hold
        if spec.drift_hold_min != 1:
            expected["drift_hold_min"] = spec.drift_hold_min
        if spec.drift_cooldown >= 0:
            expected["drift_cooldown"] = spec.drift_cooldown
    if spec.controller == "learner":
        expected.update(learner=spec.learner, round=spec.round)
    for key, value in expected.items():
        if key in meta and meta[key] != value:
            return f"{key}={meta[key]!r}, the schedule says {value!r}"
    return None


def _check_episodes(store: Path, specs: list[EpisodeSpec], race: dict,
                    compare: bool) -> None:
    """Refuses a store holding corrupt episodes, or (compare: no collection.json records its
    schedule) episodes that the schedule would not collect. Reads only; writes nothing."""
    names = episode_store.finished_episode_names(store)
    corrupt = {}
    for name in names:
        problems = episode_store.check_episode(store / name)
        if problems:
            corrupt[name] = problems[0]
    if corrupt:
        shown = ", ".join(f"{name} ({problem})" for name, problem in list(corrupt.items())[:3])
        more = f" and {len(corrupt) - 3} more" if len(corrupt) > 3 else ""
        raise ValueError(
            f"{store} holds {len(corrupt)} corrupt episode(s): {shown}{more}; move them out of "
            f"the store (python collect.py --validate {store} lists them), then rerun the same "
            f"command to collect them again")
    if not compare:
        return
    by_name = {episode_store.episode_name(spec.index): spec for spec in specs}
    for name in names:
        meta = episode_store.read_meta(store / name)
        problem = _episode_mismatch(meta, by_name.get(name), race)
        if problem:
            raise ValueError(
                f"{store} has no {SCHEDULE_FILE} and its {name} was not collected by this "
                f"schedule ({problem}); rerun with the config that collected it, or use "
                f"another --config.store")


def _check_schedule(store: Path, config, specs: list[EpisodeSpec]) -> None:
    """Records the schedule in the store; refuses a store collected with a different one, and a
    store with corrupt episodes (nothing is written then)."""
    record = {"race": _race_settings(config), "episodes": [spec_record(s) for s in specs]}
    path = store / SCHEDULE_FILE
    if path.exists():
        try:
            with open(path) as f:
                old = json.load(f)
        except (OSError, ValueError) as e:
            raise ValueError(
                f"{path} cannot be read ({' '.join(str(e).split())}); it records the store's "
                f"schedule: restore it, or delete it to have it rewritten from this config if "
                f"that is the config that collected the store") from None
        if old != record:
            raise SystemExit(
                f"error: {store} was collected with a different schedule or race settings "
                f"({path}); use another --config.store, or delete the store to start over")
        _check_episodes(store, specs, record["race"], compare=False)
        return
    _check_episodes(store, specs, record["race"], compare=True)
    fileio.write_json(path, record)


def parse_shard(text: str) -> tuple[int, int]:
    """"i/n" -> (i, n), 0 <= i < n: a shard of the schedule (episodes with index % n == i)."""
    i, sep, n = str(text).partition("/")
    try:
        shard = (int(i), int(n))
    except ValueError:
        shard = None
    if not sep or shard is None or not 0 <= shard[0] < shard[1]:
        raise ValueError(f"--shard must be i/n with 0 <= i < n (e.g. 0/2 and 1/2 on two "
                         f"machines), not {text!r}")
    return shard


def collect(config, shard: tuple[int, int] = (0, 1)) -> dict:
    """Runs the schedule of `config` until every episode is in the store; returns a summary.

    shard (i, n): only the episodes with index % n == i, so n processes (on machines that share
    the store's filesystem) fill one store together, each episode once; each shard resumes
    like a whole collection, and the store ends as one unsharded collection would leave it.
    Everything is checked before anything is written: the config's fields, the track, the
    store's schedule and its episodes (ValueError, one line)."""
    from tqdm import tqdm

    index, count = shard
    specs = _check_config(config)
    store = Path(config.store)
    _check_schedule(store, config, specs)
    mine = [s for s in specs if s.index % count == index]
    # A shard touches only its own episodes' partial writes (other shards may be writing).
    own = None if count == 1 else [episode_store.episode_name(s.index) for s in mine]
    removed = episode_store.remove_partial_episodes(store, own)
    done = set(episode_store.finished_episode_names(store))
    todo = [s for s in mine if episode_store.episode_name(s.index) not in done]
    workers_count = int(config.workers) or os.cpu_count() or 1
    workers_count = max(1, min(workers_count, len(todo))) if todo else 1
    part = f" (shard {index}/{count}: {len(mine)} of them)" if count > 1 else ""
    print(f"collect: {len(specs)} episodes in {store}{part}: {len(mine) - len(todo)} done, "
          f"{len(todo)} to run on {workers_count} worker(s)"
          + (f"; removed {len(removed)} partial" if removed else ""), flush=True)
    start = time.monotonic()
    bar = tqdm(total=len(mine), initial=len(mine) - len(todo), unit="ep",
               dynamic_ncols=True, disable=None)

    def finished(spec, meta):
        bar.write(f"  {episode_store.episode_name(spec.index)}: {meta['controller']} "
                  f"drift={spec.drift} noise={spec.noise_level} seed={spec.seed}: "
                  f"{meta['steps']} steps, return {meta['return']:.1f}, "
                  f"finished={meta['finished']}")
        done_steps.append(meta["steps"])

    done_steps: list[int] = []
    try:
        failed = workers.run_tasks(
            functools.partial(run_episode, store_dir=str(store)), todo,
            [f"episode {s.index}" for s in todo], workers=workers_count,
            initializer=_worker_init, initargs=(_race_settings(config),), bar=bar,
            on_result=finished, on_error=bar.write)
    finally:
        episode_store.remove_partial_episodes(store, own)  # left by workers that died
        bar.close()
    frames = sum(done_steps)
    elapsed = time.monotonic() - start
    summary = {"store": str(store), "episodes": len(mine), "ran": len(todo) - len(failed),
               "failed": failed, "frames": frames, "seconds": round(elapsed, 1),
               "frames_per_s": round(frames / elapsed, 2) if elapsed > 0 else None}
    print(f"collect: ran {summary['ran']} episodes, {frames} frames in {elapsed:.1f} s "
          f"({summary['frames_per_s']} frames/s)", flush=True)
    if failed:
        raise SystemExit(f"error: {', '.join(failed)} failed {workers.MAX_ATTEMPTS} times; "
                         "see the messages above, then rerun the same command")
    return summary


def print_validation(store_dir: str) -> int:
    """Prints a store's validation report; returns the exit code (1 if anything is wrong)."""
    try:
        report = episode_store.validate_store(store_dir)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{store_dir}: {len(report['valid'])} valid episodes, {report['steps']} steps; "
          f"{len(report['corrupt'])} corrupt, {len(report['partial'])} partial")
    for name, problems in report["corrupt"].items():
        print(f"  corrupt {name}: {'; '.join(problems)}")
    for name in report["partial"]:
        print(f"  partial {name} (an interrupted write; collect removes it on resume)")
    schedule = Path(store_dir) / SCHEDULE_FILE
    if schedule.exists():
        try:
            with open(schedule) as f:
                record = json.load(f)
            expected = len(record["episodes"])
            max_steps = record["race"]["max_steps"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"error: {schedule} cannot be read ({type(e).__name__}: "
                  f"{' '.join(str(e).split())}); it records the store's schedule: restore it, or "
                  f"delete it and rerun collect.py with the config that collected the store",
                  file=sys.stderr)
            return 1
        missing = expected - len(report["valid"]) - len(report["corrupt"])
        print(f"  schedule: {expected} episodes, {max(missing, 0)} not collected yet")
        if not isinstance(max_steps, int) or max_steps < 1:
            print(f"error: {schedule} records max_steps={max_steps!r}: its episodes stop after "
                  f"one step; recollect into another store with --config.max_steps >= 1",
                  file=sys.stderr)
            return 1
    return 1 if report["corrupt"] or report["partial"] else 0


def track_length(track: str) -> float:
    """The length in metres of one lap of `track`, from the game (in a fresh process)."""
    import subprocess

    code = ("from jaxkart.env import SuperTuxKartEnv; import sys; "
            "env = SuperTuxKartEnv(track=sys.argv[1], render=False); env.reset(seed=0); "
            "print('LENGTH', env._track_info.length); env.close()")
    proc = subprocess.run([sys.executable, "-c", code, track], capture_output=True, text=True,
                          check=False)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("LENGTH ")]
    if proc.returncode != 0 or not lines:
        raise ValueError(f"could not read the length of track {track!r}: "
                         f"{(proc.stderr.strip().splitlines() or ['no output'])[-1]}")
    return float(lines[-1].split()[1])


def repair_rewards(store_dir: str) -> int:
    """Caps the stored progress at laps x track length (episodes collected before that fix).

    Rewrites rewards, returns-to-go, meta "return" and "distance" of the episodes whose progress
    went past the finish, marks every episode meta["progress_cap"]; idempotent and resumable.
    Returns the exit code.
    """
    try:
        store = episode_store.EpisodeStore(store_dir)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    lengths, changed = {}, []
    for episode in store:
        meta = episode.meta
        if "progress_cap" in meta:
            continue
        track, laps = meta.get("track"), int(meta.get("laps", 1))
        if track not in lengths:
            lengths[track] = track_length(track)
        limit = laps * lengths[track]
        rewards = np.asarray(episode.rewards)
        capped = episode_store.cap_progress(rewards, limit)
        new_return = float(capped.astype(np.float64).sum())
        if not np.array_equal(capped, rewards):
            changed.append(f"{episode.name}: return {meta.get('return', float('nan')):.1f} -> "
                           f"{new_return:.1f}")
        episode_store.rewrite_rewards(episode.path, capped, {
            "progress_cap": limit, "return": new_return,
            "distance": min(float(meta.get("distance", limit)), limit)})
    print(f"{store_dir}: progress capped at laps x track length; {len(changed)} episodes changed")
    for line in changed:
        print(f"  {line}")
    return 0
