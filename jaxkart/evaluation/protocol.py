"""The paper's evaluation protocol and the controllers it compares.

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
"coach_drift" (drift on: the paper's Baseline), "coach_macro" (the drift coach with the DTs' drift
macro, controllers.DRIFT_MACRO: each drift it starts held 16 steps, then none for 6; a reference
line for the DTs that drive with it, not the paper's), "ai" (the game's AI), any number of
Decision Transformers "[NAME=]dt:<workdir>[@best|@latest][#target=R][#drift_threshold=L]
[#drift_sample=1[#drift_band=B]][#drift_from_aim=1][#hold=H[#cooldown=C]][#acceleration_threshold=T]" (R: that DT's own target return, instead of
--target_return; for a sweep, one name per target; L: it drifts when its drift logit exceeds L,
not 0; drift_sample=1: it drifts with its predicted probability, each step a draw seeded by the
run's seed, and drift_band=B draws only the decisions whose logit is within B of 0; drift_from_aim=1, for a DT with an aim head (model.aim_head): it drifts by the coach's
rule on the aim point it predicts, not by its drift output (drift_from_exact_aim=1: on the exact
aim point, privileged: a diagnostic of what its own onsets cost); hold=H: each drift it starts is held
H steps, then none for C, default 0: the drift macro of controllers.DriftHold; T in (0, 1):
its acceleration is full where the head's output exceeds T, none elsewhere, 0: the output as it
is, default: its model config's model.acceleration_threshold), and
aim-point planners
"[NAME=]planner:<workdir>[@best|@latest]" (the coach's heuristic, drift on, driving from the
aim point a trained CNN predicts from the frame; "planner_nodrift:" never drifts). DTs and
planners are rendered; the others run without graphics.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from jaxkart.controllers import DRIFT_MACRO

FORMAT_VERSION = 1
UNPERTURBED = "unperturbed"  # the "run" of the unperturbed lap's record
IMAGE_SHAPE = (96, 128, 3)
BUILTIN_CONTROLLERS = {
    "coach": "aim-point coach, drift off",
    "coach_drift": "aim-point coach, drift on",
    "coach_macro": "aim-point coach, drift on, each drift held 16 steps then none for 6",
    "ai": "the game's AI",
}
CONTROLLER_HELP = ("use coach, coach_drift, coach_macro, ai, "
                   "[NAME=]dt:<workdir>[@best|@latest][#target=R|#target_per_metre=K]"
                   "[#drift_threshold=L][#drift_sample=1[#drift_band=B]][#drift_from_aim=1]"
                   "[#hold=H[#cooldown=C]][#acceleration_threshold=T] or "
                   "[NAME=]planner[_nodrift]:<workdir>[@best|@latest] (comma-separated)")
# Controllers loaded from a training workdir: kind -> the kind of the spec.
WORKDIR_CONTROLLERS = {"dt": "dt", "planner": "planner", "planner_nodrift": "planner"}
# "#key=value" after a dt: controller's workdir; target_per_metre: the first return-to-go is that
# many times the track's lap length (times the laps), for a model that drives many tracks.
DT_OPTIONS = ("target", "target_per_metre", "drift_threshold", "drift_sample", "drift_band",
              "hold", "cooldown", "drift_from_aim", "drift_from_exact_aim",
              "acceleration_threshold")
DIFFICULTIES = (0, 1, 2)  # the race difficulties the game takes (jaxkart.env)


class EvaluationError(RuntimeError):
    """Bad input to an evaluation (a clear, one-line reason); nothing was written."""


@dataclass(frozen=True)
class ControllerSpec:
    """A controller to evaluate. kind: "coach", "coach_drift", "coach_macro", "ai", "dt" or
    "planner"."""

    name: str  # shown in the tables; also its directory under runs/ (sanitised)
    kind: str
    workdir: str | None = None  # dt, planner: the training workdir
    which: str = "best"  # dt, planner: "best" (lowest validation loss) or "latest" checkpoint
    image_shape: tuple[int, int, int] = IMAGE_SHAPE  # rendered frame size (a model's own)
    checkpoint_step: int | None = None  # dt, planner: the step of the checkpoint evaluated
    drift: bool = True  # planner: the coach's heuristic may drift (planner_nodrift: never)
    target_return: float | None = None  # dt: its own first return-to-go (None: the protocol's)
    drift_threshold: float | None = None  # dt: drift when the logit exceeds it (None: 0)
    target_per_metre: float | None = None  # dt: target_return = this * the track's laps' length
    drift_sample: bool = False  # dt: drift with its predicted probability (seeded draws)
    drift_band: float = 0.0  # dt, with drift_sample: draw only logits within this of 0 (0: all)
    hold_steps: int = 0  # dt, coach_macro: each drift it starts held this many steps (0: none)
    cooldown_steps: int = 0  # dt, coach_macro, with hold_steps: then no drift for this many
    drift_from: str = ""  # dt: "aim" (with an aim head): drift by the coach's rule on its
    # predicted aim; "exact_aim": on the exact one (privileged, a diagnostic); "": its output
    acceleration_threshold: float | None = None  # dt: full throttle where the output exceeds
    # it, none elsewhere (0: the output as it is; None: the model config's)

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
        if self.target_per_metre is not None:
            out["target_per_metre"] = self.target_per_metre
        if self.drift_sample:
            out["drift_sample"] = True
        if self.drift_band:
            out["drift_band"] = self.drift_band
        if self.hold_steps:
            out.update(hold_steps=self.hold_steps, cooldown_steps=self.cooldown_steps)
        if self.drift_from:
            out["drift_from"] = self.drift_from
        if self.acceleration_threshold is not None:
            out["acceleration_threshold"] = self.acceleration_threshold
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


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "controller"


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
            raise EvaluationError(f"controller {text!r}: after '#' give target=<a number>, "
                                  f"target_per_metre=<a number>, drift_threshold=<a number>, "
                                  f"drift_sample=1, drift_band=<a number>, drift_from_aim=1, "
                                  f"drift_from_exact_aim=1, acceleration_threshold=<0..1>, "
                                  f"hold=<steps> or "
                                  f"cooldown=<steps>, each "
                                  f"once, e.g. "
                                  f"dt:runs/full#target=300#drift_threshold=-1")
        if key in ("drift_sample", "drift_from_aim", "drift_from_exact_aim") and number not in (
                0.0, 1.0):
            raise EvaluationError(f"controller {text!r}: {key} is 1 (on) or 0, not {value}")
        if key in ("hold", "cooldown") and (number != int(number)
                                            or number < (1 if key == "hold" else 0)):
            raise EvaluationError(f"controller {text!r}: {key} is a whole number of steps "
                                  f"(hold >= 1, cooldown >= 0), not {value}")
        values[key] = number
    if not 0.0 <= values.get("acceleration_threshold", 0.0) < 1.0:
        raise EvaluationError(f"controller {text!r}: #acceleration_threshold=T needs 0 <= T < 1 "
                              f"(full throttle where the output exceeds T; 0: the output as it is)")
    if "drift_band" in values and (values["drift_band"] <= 0 or not values.get("drift_sample")):
        raise EvaluationError(f"controller {text!r}: #drift_band=B needs B > 0 and "
                              f"#drift_sample=1 (it bounds the sampled decisions)")
    if "cooldown" in values and "hold" not in values:
        raise EvaluationError(f"controller {text!r}: #cooldown= needs #hold=H (the steps a "
                              f"drift is held before the cooldown)")
    if prefix != "dt":
        raise EvaluationError(f"controller {text!r}: #{'/#'.join(values)}= is for dt: "
                              f"controllers only (a planner has no return to condition on)")
    return values


def parse_controller(text: str) -> ControllerSpec:
    """"coach" | "coach_drift" | "coach_macro" | "ai" |
    "[NAME=]<kind>:<workdir>[@best|@latest][#target=R][#drift_threshold=L]"
    -> a spec, kind one of dt, planner, planner_nodrift (the # options: dt only).

    The default name is "<kind>:<workdir's basename>" (plus "@latest" for the latest
    checkpoint).
    """
    text = text.strip()
    if text == "coach_macro":
        return ControllerSpec(name=text, kind=text, hold_steps=DRIFT_MACRO[0],
                              cooldown_steps=DRIFT_MACRO[1])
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
    target_per_metre = options.get("target_per_metre")
    drift_sample = bool(options.get("drift_sample", 0.0))
    drift_band = float(options.get("drift_band", 0.0))
    drift_from = ("aim" if options.get("drift_from_aim") else "") + (
        "exact_aim" if options.get("drift_from_exact_aim") else "")
    if drift_from not in ("", "aim", "exact_aim"):
        raise EvaluationError(f"controller {text!r}: give #drift_from_aim or "
                              f"#drift_from_exact_aim, not both")
    hold_steps, cooldown_steps = int(options.get("hold", 0)), int(options.get("cooldown", 0))
    acceleration_threshold = options.get("acceleration_threshold")
    if target_return is not None and target_per_metre is not None:
        raise EvaluationError(f"controller {text!r}: give #target or #target_per_metre, not both")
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
    if target_per_metre is not None and not named:
        name += f"#target_per_metre={target_per_metre:g}"
    if drift_threshold is not None and not named:
        name += f"#drift_threshold={drift_threshold:g}"
    if drift_sample and not named:
        name += "#drift_sample=1"
    if drift_band and not named:
        name += f"#drift_band={drift_band:g}"
    if drift_from and not named:
        name += f"#drift_from_{drift_from}=1"
    if hold_steps and not named:
        name += f"#hold={hold_steps}#cooldown={cooldown_steps}"
    if acceleration_threshold is not None and not named:
        name += f"#acceleration_threshold={acceleration_threshold:g}"
    return ControllerSpec(name=name, kind=WORKDIR_CONTROLLERS[prefix],
                          workdir=repo_relative(workdir), which=which,
                          drift=prefix != "planner_nodrift", target_return=target_return,
                          drift_threshold=drift_threshold, target_per_metre=target_per_metre,
                          drift_sample=drift_sample, drift_band=drift_band,
                          hold_steps=hold_steps,
                          cooldown_steps=cooldown_steps, drift_from=drift_from,
                          acceleration_threshold=acceleration_threshold)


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


# The default time limit per metre of lap: the reference's 850 steps on lighthouse's 880 m
# (0.966; the coach needs 0.6-0.8 steps per metre on every race track, the AI 0.7-0.85).
TIME_LIMIT_PER_METRE = 850 / 880


def time_limit(length: float, laps: int = 1) -> int:
    """The default --max_steps of a track whose lap is `length` metres: TIME_LIMIT_PER_METRE
    steps per metre of its laps, rounded up (lighthouse: 850, the reference's), so a longer
    track gets a longer limit."""
    return int(math.ceil(TIME_LIMIT_PER_METRE * float(length) * int(laps) - 1e-6))


def perturbation(seed: int, max_steps: int = 15) -> np.ndarray:
    """Run `seed`'s start perturbation: steer values float64 [n], n in [1, max_steps].

    The same for every controller (it depends on the seed only).
    """
    rng = np.random.default_rng([seed, 0x5EED])
    n = int(rng.integers(1, max_steps + 1))
    return rng.uniform(-1.0, 1.0, n)
