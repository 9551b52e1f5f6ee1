"""DAgger rounds on several training tracks, end to end, as one plan a config file instantiates
(five_dagger.py, quick_dagger.py, ten_dagger.py): its collections, trainings, screens, protocol
and report.

Round N on a training track: `groups`' laps driven by round N-1's DT (round 0: `start`), the
coach acting instead with probability 0.5 ** N at each step in a group called "mixed"
(DAgger's geometric schedule) and never in one called "alone" (the DT's own states, where it
fails: recovery labels), from the protocol's start perturbation (up to 15 steps), asked for the
protocol's target (evaluate_models.TARGET_PER_METRE times the track's length). The coach's
action is every step's label. Race seeds `seed` + 1000 * (the track's index in split.TRAIN) +
100 N + i. Round N's model (<r>/<round name>): round N-1's, trained on end to end
(volume.END_TO_END: batch 8, lr 1e-4 cosine, the coach's steer as labels) on `coach_stores`
and every round's laps up to N (and `prior_rounds`, an earlier plan's), those `upweight` times
each; in the first `gray_rounds` rounds also its grayscale twin (<r>/<name>_gray: the same data
and steps, from round N-1's twin, round 0's RGB stem summed over the colours).
With `exports` set, each model is exported (jaxkart.export: its best checkpoint's parameters,
about 6 MB) to <exports>/<name> as soon as it is trained, and every later stage reads it from
there; a training whose export exists is done. Committed, the exports carry a plan over to a
machine that has lost runs/ and data/: the rerun command collects the rounds' stores again (from
the same models and seeds) and trains only what has no export.
"""

import dataclasses
from pathlib import Path

from configs import collect_small
from configs.tracks import collect, dagger, end_to_end, evaluate_models, multitrack, split, volume

BASELINES = "coach,coach_drift,ai"


@dataclasses.dataclass(frozen=True)
class Rounds:
    config: str  # the config file whose get_config("<track>_<N>") is collect_config's
    tracks: tuple[str, ...]
    r: str  # the runs directory: models, screens, evaluations
    data: str  # the rounds' stores: <data>/r<N>/<track>
    start: str  # round 0's learner (a training workdir or an export)
    coach_stores: tuple[str, ...]  # every round trains on these too
    rounds: tuple[tuple[str, int], ...]  # each round's model: name, training steps
    seed: int
    label: str  # the screens' rows: DriftModel_<label>_<round name>[_gray]
    groups: tuple[tuple[str, int], ...] = (("mixed", 5), ("alone", 5))
    upweight: int = 3
    gray_rounds: int = 0
    max_steps: int = 1200  # above every training track's time limit (candela_city's 1,051)
    exports: str = ""  # where each trained model is exported and read from ("": its workdir)
    train_args: tuple[str, ...] = ()  # more flags of every round's training
    prior_rounds: tuple[str, ...] = ()  # an earlier plan's round stores: trained on like its own

    def store(self, track: str, n: int) -> str:
        return f"{self.data}/r{n}/{track}"

    def workdir(self, n: int, gray: bool = False) -> str:
        if n == 0:
            return self.start
        if gray and n > self.gray_rounds:
            raise ValueError(f"round {n} has no grayscale twin (gray rounds: 1..{self.gray_rounds})")
        return f"{self.r}/{self.rounds[n - 1][0]}" + ("_gray" if gray else "")

    def model(self, n: int, gray: bool = False) -> str:
        """Where later stages read round n's model: its export, or its workdir."""
        workdir = self.workdir(n, gray)
        return f"{self.exports}/{Path(workdir).name}" if self.exports and n else workdir

    def export_stage(self, workdir: str, row: str) -> list[dict]:
        """[] without exports; else the stage that exports `workdir`'s best checkpoint."""
        if not self.exports:
            return []
        out = f"{self.exports}/{Path(workdir).name}"
        return [dict(name=f"export_{Path(workdir).name}", run="report", module="jaxkart.export",
                     args=[workdir, out, "--name", row], skip_if=f"{out}/model.json")]

    def collect_config(self, arg: str):
        """collect.py's config for "<track>_<N>": round N's laps on that track."""
        track, n = dagger.parse_round(arg, self.tracks, len(self.rounds))
        config = collect_small.get_config()
        config.track = track
        config.store = self.store(track, n)
        config.base_seed = self.seed + 1000 * split.TRAIN.index(track) + 100 * n
        config.max_steps = self.max_steps
        beta = {"mixed": 0.5 ** n, "alone": 0.0}
        config.schedule = [dict(controller="learner", learner=f"dt:{self.model(n - 1)}",
                                beta=beta[group], drift=True,
                                target_per_metre=[evaluate_models.TARGET_PER_METRE],
                                perturb_max_steps=15, round=n, episodes=episodes)
                           for group, episodes in self.groups]
        return config

    def _train(self, name: str, steps: int, workdir: str, stores, upweighted, init_from: str,
               *flags: str) -> dict:
        """An end-to-end training on `coach_stores` and `stores`, `upweighted` of them weighted
        `upweight` times."""
        weights = [f"--config.data.upweight={self.upweight}", "--config.data.upweight_fraction=1.0",
                   f"--config.data.upweight_stores={','.join(upweighted)}"] if upweighted else []
        return volume.train(name, *volume.END_TO_END, *flags, f"--config.train.steps={steps}",
                            "--config.train.eval_every=250", "--config.train.checkpoint_every=100",
                            *weights, *self.train_args, workdir=workdir,
                            store=",".join([*self.coach_stores, *stores]), init_from=init_from)

    def base_stages(self, name: str, steps: int, init_from: str, upweighted=()) -> list[dict]:
        """Round 0's learner, `start` (its export): `name` trained `steps` from `init_from` on
        `coach_stores` and `upweighted` (those weighted up), then exported; done where `start`
        holds a model."""
        workdir = f"{self.r}/{name}"
        stage = self._train(name, steps, workdir, upweighted, upweighted, init_from)
        return [{**stage, "skip_if": f"{self.start}/model.json"},
                *self.export_stage(workdir, f"DriftModel_{self.label}_{name}")]

    def round_stores(self, n: int) -> list[str]:
        """The round stores round n's model trains on (and weights up): prior_rounds, rounds 1..n."""
        return [*self.prior_rounds,
                *(self.store(t, k) for k in range(1, n + 1) for t in self.tracks)]

    def variant_stages(self, n: int, name: str, steps: int, *flags: str) -> list[dict]:
        """A variant of round n's model (<r>/<name>): round n's model trained `steps` more on
        round n's data with `flags`, then exported (DriftModel_<label>_<name>); done where its
        export exists."""
        workdir = f"{self.r}/{name}"
        stage = self._train(name, steps, workdir, self.round_stores(n), self.round_stores(n),
                            self.model(n), *flags)
        if self.exports:
            stage["skip_if"] = f"{self.exports}/{name}/model.json"
        return [stage, *self.export_stage(workdir, f"DriftModel_{self.label}_{name}")]

    def train_round(self, n: int, gray: bool = False) -> dict:
        """Round n's model; `gray`: its grayscale twin."""
        rounds = self.round_stores(n)
        name, steps = self.rounds[n - 1]
        stage = self._train(name + ("_gray" if gray else ""), steps, self.workdir(n, gray), rounds,
                            rounds, self.model(n - 1, gray), *([multitrack.GRAY] if gray else []))
        if self.exports:
            stage["skip_if"] = f"{self.model(n, gray)}/model.json"
        return stage

    def evaluate(self, name: str, track: str, models: str, runs: int, out: str, *extra) -> dict:
        return end_to_end.evaluate_stage(name, track, f"{BASELINES},{models}", runs, out, *extra)

    def round_stages(self) -> list[dict]:
        """Every round's collections, model(s) and screens (race seeds 9000+, 10 runs a track,
        every round so far, RGB and gray, in one table per track: an evaluation rerun with a
        controller more plays only that one)."""
        out = []
        for n, (name, _) in enumerate(self.rounds, 1):
            out += [dict(name=f"collect_{t}_{name}", run="collect",
                         config=f"{self.config}:{t}_{n}") for t in self.tracks]
            for gray in (False, True)[:1 + (n <= self.gray_rounds)]:
                out += [self.train_round(n, gray)] + self.export_stage(
                    self.workdir(n, gray), f"DriftModel_{self.label}_{name}" + "_gray" * gray)
            models = ",".join(
                f"DriftModel_{self.label}_{m}{g}=dt:{self.model(k, bool(g))}{end_to_end.TARGET}"
                for k, (m, _) in enumerate(self.rounds[:n], 1)
                for g in ("", "_gray")[:1 + (k <= self.gray_rounds)])
            out += [self.evaluate(f"screen_{name}_{t}", t, models, 10, f"{self.r}/screen/{t}",
                                  "--base_seed", "9000") for t in self.tracks]
        return out

    def protocol_stages(self, picks: tuple[tuple[int | str, str], ...], report: str) -> list[dict]:
        """Each pick, (n, row) pairs, as its `row` on the protocol (20 runs, seeds 1234+, beside
        the coaches and the AI) on the training tracks, then on every held-out track, then the
        report. n: a round (its RGB model), or a model's path (a variant's export). One
        evaluation a track holds every pick: a pick added later plays only its own runs, and
        summary.json keeps the earlier picks' rows."""
        model = ",".join(f"{row}=dt:{self.model(n) if isinstance(n, int) else n}"
                         f"{end_to_end.TARGET}" for n, row in picks)
        out = [self.evaluate(f"eval_{t}", t, model, 20, f"{self.r}/eval/{t}") for t in self.tracks]
        out += [self.evaluate(f"heldout_{t}", t, model, 20, f"{self.r}/eval/{t}")
                for t in end_to_end.HELD_OUT]
        return out + [dict(name="report", run="report", module="jaxkart.track_report",
                           args=["--evals", f"{self.r}/eval", "--out", report,
                                 "--train", ",".join(self.tracks)])]


def coach_stores(tracks, suffix: str = "") -> tuple[str, ...]:
    """collect.py's stores of `tracks` (`suffix` "_x5": the 150-lap ones)."""
    return tuple(collect.store(f"{t}{suffix}") for t in tracks)
