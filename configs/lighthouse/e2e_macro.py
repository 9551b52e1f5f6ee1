"""The drift macro's data with an encoder trained end to end: a DriftModel for lighthouse that
starts from the multi-track DT (configs/tracks/end_to_end.py), whose encoder learned to steer
from the frames with the coach's steer as its label.

    python -m jaxkart.experiment configs/lighthouse/e2e_macro.py

Session 17 found that the lighthouse DTs, all on the paper's frozen autoencoder, steer a line
of their own: on it the coach's own drift rule fires on 63-66 % of the steps, against 16 % on
the coach's line, so the coach's onsets crash them (docs/closed_loop.md). The only DT here
with an encoder trained end to end, the multi-track one, laps lighthouse 20/20 in 608 without
drifting. Here it trains on the coach's laps driven with the macro itself (the "start"
recipe's 300 laps, configs/collect_hold_macro.py and collect_hold_macro_start.py), the best
tenth by return counting three times, end to end (volume.py's recipe), and drives with the
macro (16, 6). Then a screen on race seeds 9000+ (10 runs), at two target returns, beside the
coach with the macro; then the screen's pick on the protocol (stages.evaluation: the
closed-loop lane's evaluation directory, 20 runs, seeds 1234+).
"""

from configs.lighthouse import dt, paths
from configs.lighthouse import stages as s
from configs.tracks import end_to_end, volume

R = f"{paths.CLOSED}/drift_e2e_macro"
INIT = f"{end_to_end.R}/{end_to_end.STAGES[-1][0]}"
STEPS = 1000
TARGETS = (300, 360)  # the hold data's returns: about 280-306 (noiseless 296-306)
PICKED = 300  # by seed 0's screen (below)
SEEDS = (0, 1, 2)  # training seeds: config.seed = data.shuffle_seed


def workdir(seed: int = 0, r: str = R) -> str:
    return r + (f"_s{seed}" if seed else "")


def controllers(name: str = "DriftModel_e2e_macro_t{t}", targets=TARGETS, seed: int = 0,
                r: str = R) -> list[str]:
    hold, cooldown = dt.MACRO
    return [f"{name.format(t=t)}=dt:{workdir(seed, r)}#target={t}#hold={hold}#cooldown={cooldown}"
            for t in targets]


def row(seed: int, name: str = "DriftModel_e2e_macro_s{seed}", r: str = R,
        picked: int = PICKED) -> str:
    """The protocol's row of a training seed, at the target seed 0's screen picked."""
    [out] = controllers(name.format(seed=seed), (picked,), seed, r)
    return out


# What a family adds to the DriftModel's training (dt.py's full_macro and bc_macro alike): the
# FullModel learns its acceleration too; its behaviour-cloning control sees no returns.
FAMILY_ARGS = {
    "drift": [],
    "full": ["--config.model.predict=('steer', 'acceleration', 'drift')"],
    "bc": ["--config.model.predict=('steer', 'acceleration', 'drift')",
           "--config.model.condition_on_return=False"],
}


def recipe_args(seed: int, steps: int = STEPS) -> list[str]:
    """The end-to-end recipe's flags for a training seed (after volume.END_TO_END): its steps,
    evaluation and checkpoint intervals, the best tenth by return three times, the seeds."""
    return [f"--config.train.steps={steps}", "--config.train.eval_every=250",
            "--config.train.checkpoint_every=100", "--config.data.upweight_fraction=0.1",
            "--config.data.upweight=3", f"--config.seed={seed}",
            f"--config.data.shuffle_seed={seed}"]


def train(seed: int, r: str = R, init: str = INIT, family: str = "drift") -> dict:
    return volume.train(
        workdir(seed, r).rsplit("/", 1)[-1], *volume.END_TO_END, *recipe_args(seed),
        *FAMILY_ARGS[family],
        workdir=workdir(seed, r), store=f"{paths.HOLD_MACRO},{paths.HOLD_START}", init_from=init)


def collections() -> list[dict]:
    """The macro's two stores: the coach's laps driven with the macro, from the start line and
    from perturbed starts (the "start" recipe's 300 laps)."""
    return [dict(name="collect_hold_macro", run="collect", config="configs/collect_hold_macro.py"),
            dict(name="collect_hold_macro_start", run="collect",
                 config="configs/collect_hold_macro_start.py")]


def screen(name: str, r: str, out: str, label: str = "DriftModel_e2e_macro_t{t}") -> dict:
    """Seed 0's model at TARGETS on race seeds 9000+ (10 runs), beside the coaches."""
    return dict(name=name, run="evaluate",
                args=["--controllers",
                      ",".join(["coach_drift", "coach_macro", *controllers(label, r=r)]),
                      "--runs", "10", "--base_seed", "9000", "--out", out])


def stages():
    before = end_to_end.training()
    out = before + collections() + [
        train(0), screen("screen_e2e_macro", R, "runs/screen/e2e_macro")]
    # The screen's pick (session 17: target 300, 10/10 in a median of 589, mean 590.6, faster
    # than the drift coach on all 10; target 360: 588.5, mean 591.6, 9 of 10) on the protocol,
    # in the closed-loop lane's evaluation beside the coaches and coach_macro; then each other
    # training seed, trained and played the same way.
    out.append(s.evaluation("eval_e2e_macro", ["coach_macro", row(0)]))
    for seed in SEEDS[1:]:
        out += [train(seed), s.evaluation(f"eval_e2e_macro_s{seed}", ["coach_macro", row(seed)])]
    return out
