"""The paper's step 4 on the end-to-end DriftModel (configs/lighthouse/e2e_macro_shipped.py):
it drives, its laps join the macro coach's, and training continues, round after round.

    python -m jaxkart.experiment configs/lighthouse/e2e_rounds.py

Round N of training seed S: the lane's DriftModel of round N-1 (round 0: e2e_macro_shipped's
drift_e2e_shipped[_sS]) drives 30 laps alone with the drift macro at the targets 300, 320 and
340 from the protocol's kind of start (dagger_collect.py:e2mN[_sS]), and 30 more with
correlated steering noise (e2xN[_sS]); the coach labels every step. Two trainings continue
from the round before, ROUND_STEPS steps each, with e2e_macro's recipe (encoder end to end,
batch 8, the best tenth by return counting three times):
- drift_e2e_rN[_sS], the Online DT's way: the macro coach's laps and the DT's own noiseless
  laps, each step's executed action as its target, with its true return-to-go;
- drift_e2e_rN_expert[_sS], DAgger's labels: the same and the noisy laps too, the coach's
  steer as the steer target wherever the DT drove (the recipe's data.action_labels), the
  executed drift and acceleration;
- drift_e2e_rN_expert_drift[_sS] (seed 0), DAgger's labels for the drift decision too: the
  same data, the coach's steer and its own drift decision (no hold: with the macro at
  inference only the onsets count) as targets wherever the DT drove (expert_steer_drift).
  Session 20 found the DTs skip drifts that the coach, on the DT's own line, starts
  (`python -m jaxkart.dataset_stats data/closed_loop/e2m_r1 --onsets 20`).
Then a screen on race seeds 9000+ (10 runs) beside the round before, and the screen's pick on
the protocol (20 runs, seeds 1234+, the closed-loop lane's evaluation directory). After the
DriftModel's seeds, the FullModel (e2e_macro_shipped's full_e2e_shipped[_sS], its acceleration
learned too) and then its behaviour-cloning control (bc_e2e_shipped[_sS], no returns), seed
by seed, each from its own round 0 through the same rounds with the lane's labels (their
rollouts f2mN[_sS], f2xN[_sS] and b2mN[_sS], b2xN[_sS]).
"""

from configs.lighthouse import dt, e2e_macro, e2e_macro_shipped, paths
from configs.lighthouse import stages as s
from configs.tracks import volume

ROUNDS = 1
ROUND_STEPS = 500
SEEDS = (0, 1, 2)
# Seed 0 trains both label variants; the other seeds the one its protocol rows favoured
# (session 19: drift_e2e_r1_expert 589, mean 589.4, 20/20; drift_e2e_r1 592, mean 592.6, 20/20).
LABELS_AFTER_SEED_0 = ("expert",)
# The other families' training seeds through the rounds, in the order they run: the FullModel
# (its acceleration learned too), then the behaviour-cloning control (the FullModel's network
# without returns), each with the lane's labels.
OTHER_SEEDS = {"full": (0, 1, 2), "bc": (0, 1, 2)}
FULL_SEEDS = OTHER_SEEDS["full"]
# family: (its rollouts without and with steering noise, its rows' model name)
FAMILIES = {"drift": (("e2m", "e2x"), "DriftModel"), "full": (("f2m", "f2x"), "FullModel"),
            "bc": (("b2m", "b2x"), "BC")}
TARGETS = (300, 340)  # the screen's targets: round 0's pick, and the rollouts' highest
# By round 1's seed-0 screen (session 19, runs/screen/e2e_r1, 10 runs on seeds 9000+; round 0
# at 300: 589, mean 589.6, 10/10): drift_e2e_r1 at 300 588 (mean 591.5) and at 340 588 (mean
# 590.2), both 10/10; drift_e2e_r1_expert at 300 589.5 with 9/10, at 340 589.5 (mean 593) 10/10.
PICKED = {"executed": 340, "expert": 340, "expert_drift": 340}
# The FullModel's round 1, by its own screen (session 19, runs/screen/full_e2e_r1; round 0 at
# 300: 591, 10/10): target 300 595.5 (mean 596.1), 340 597 (mean 597.1), both 10/10.
FULL_PICKED = 300
BC_PICKED = 300  # it plays with no return: e2e_macro_shipped's row, its target ignored
ROW = {"executed": "{model}_e2e_r{n}_s{seed}", "expert": "{model}_e2e_r{n}_expert_s{seed}",
       "expert_drift": "{model}_e2e_r{n}_drift_s{seed}"}
# each variant's workdir tail, and its training's data.action_labels (None: the recipe's own,
# expert_steer)
TAIL = {"executed": "", "expert": "_expert", "expert_drift": "_expert_drift"}
LABELS = {"executed": "executed", "expert": None, "expert_drift": "expert_steer_drift"}


def _suffix(seed: int) -> str:
    return f"_s{seed}" if seed else ""


def workdir(n: int, seed: int = 0, labels: str = "executed", family: str = "drift") -> str:
    """The lane's model of round n (0: e2e_macro_shipped's) of a training seed and family;
    labels "expert": round n's DAgger-labelled control."""
    if n == 0:
        return e2e_macro.workdir(seed, e2e_macro_shipped.workdir_base(family))
    return f"{paths.CLOSED}/{family}_e2e_r{n}{TAIL[labels]}{_suffix(seed)}"


LANE = "expert"  # the variant the lane goes on from: its seed-0 protocol rows' better
# The drift-label variant's own rounds (seed 0): from round 2 on its round N-1 drives the
# rollouts (d2mN, d2xN) and its training continues from it, its labels expert_steer_drift.
DRIFT_LABEL_ROUNDS = 2
DRIFT_LABEL = "expert_drift"
# The fast laps alone: the lane's round-1 model trained TOP_STEPS more on the best TOP_FRACTION
# of round 1's training laps by return (data.top_fraction; the macro coach's laps below 580
# steps drift where the DT does not: docs/closed_loop.md, session 20).
TOP_FRACTION = 0.25
TOP_STEPS = 500
# From round 2 on (seed 0), the fast-laps model of round N-1 drives the rollouts (t2mN, t2xN),
# they join the data, and training on its best TOP_FRACTION continues from it.
TOP_ROUNDS = 2


def learner(n: int, seed: int = 0, family: str = "drift") -> str:
    """Who drives round n + 1's rollouts, and whom its trainings start from: the lane's
    round-n model."""
    return workdir(n, seed, LANE, family)


def drift_label_learner(n: int, seed: int = 0) -> str:
    """Who drives the drift-label variant's round n + 1: its round n (round 1's rollouts are
    the lane's, by round 0)."""
    return workdir(n, seed, DRIFT_LABEL) if n >= 1 else learner(0, seed)


def stores(n: int, seed: int = 0, labels: str = "executed", family: str = "drift") -> str:
    lanes = FAMILIES[family][0]
    rollouts = lanes[:1] if labels == "executed" else lanes

    def lanes_of(r: int):  # the drift-label variant's own rollouts from round 2 on
        return ("d2m", "d2x") if labels == DRIFT_LABEL and r >= 2 else rollouts
    return ",".join([paths.HOLD_MACRO, paths.HOLD_START]
                    + [f"{paths.DAGGER_DATA}/{lane}_r{r}{_suffix(seed)}"
                       for r in range(1, n + 1) for lane in lanes_of(r)])


def train(n: int, seed: int = 0, labels: str = "executed", family: str = "drift") -> dict:
    r = workdir(n, seed, labels, family)
    start = drift_label_learner(n - 1, seed) if labels == DRIFT_LABEL else learner(n - 1, seed,
                                                                                   family)
    label_args = [f"--config.data.action_labels={LABELS[labels]}"] if LABELS[labels] else []
    return volume.train(
        r.rsplit("/", 1)[-1], *volume.END_TO_END, *e2e_macro.recipe_args(seed, ROUND_STEPS),
        *label_args, *e2e_macro.FAMILY_ARGS[family],
        workdir=r, store=stores(n, seed, labels, family), init_from=start)


def _name(n: int, seed: int, labels: str, family: str) -> str:
    return ROW[labels].format(model=FAMILIES[family][1], n=n, seed=seed)


def controllers(n: int, seed: int, labels: str, targets, family: str = "drift") -> list[str]:
    name = _name(n, seed, labels, family).replace(f"_s{seed}", "_t{t}")
    return e2e_macro.controllers(name, targets, r=workdir(n, seed, labels, family))


def row(n: int, seed: int = 0, labels: str = "executed", family: str = "drift") -> str:
    picked = {"drift": PICKED[labels], "full": FULL_PICKED, "bc": BC_PICKED}[family]
    [out] = e2e_macro.controllers(_name(n, seed, labels, family), (picked,),
                                  r=workdir(n, seed, labels, family))
    return out


def screen(n: int, family: str = "drift", variants=tuple(ROW)) -> dict:
    model, tail = FAMILIES[family][1], "" if family == "drift" else f"_{family}"
    before = e2e_macro.controllers(f"{model}_e2e_r{n - 1}_t{{t}}",
                                   (e2e_macro_shipped.PICKED[family],),
                                   r=workdir(n - 1, family=family))
    rows = [c for labels in variants for c in controllers(n, 0, labels, TARGETS, family)]
    return _screen(f"screen{tail}_e2e_r{n}", [*before, *rows],
                   f"runs/screen/{family + '_' if tail else ''}e2e_r{n}")


def _collections(lanes, n: int, seed: int = 0) -> list[dict]:
    """Round n's rollouts of a training seed, one stage per lane (dagger_collect.py)."""
    return [dict(name=f"collect_{lane}_r{n}{_suffix(seed)}", run="collect",
                 config=f"configs/lighthouse/dagger_collect.py:{lane}{n}{_suffix(seed)}")
            for lane in lanes]


def _screen(name: str, rows, out: str) -> dict:
    """A screen on race seeds 9000+ (10 runs), beside the two coaches with the drift."""
    return dict(name=name, run="evaluate",
                args=["--controllers", ",".join(["coach_drift", "coach_macro", *rows]),
                      "--runs", "10", "--base_seed", "9000", "--out", out])


def stages():
    # round 0: e2e_macro_shipped's collections and DriftModels (found done once trained there)
    out = e2e_macro.collections() + [
        e2e_macro.train(seed, e2e_macro_shipped.workdir_base("drift"), e2e_macro_shipped.INIT)
        for seed in SEEDS]
    for n in range(1, ROUNDS + 1):
        for seed in SEEDS:
            out += _collections(("e2m", "e2x"), n, seed)
            variants = tuple(ROW) if seed == 0 else LABELS_AFTER_SEED_0
            out += [train(n, seed, labels) for labels in variants]
            if seed == 0:
                out.append(screen(n))
            out.append(s.evaluation(f"eval_e2e_r{n}{_suffix(seed)}",
                                    ["coach_macro", *(row(n, seed, labels) for labels in variants)]))
    out += _drift_label_lane() + _top_lane()
    for family, seeds in OTHER_SEEDS.items():
        out += [stage for seed in seeds for stage in _other_lane(family, seed)]
    return out


def top_workdir(seed: int = 0, n: int = 1) -> str:
    return f"{paths.CLOSED}/drift_e2e_r{n}_top{_suffix(seed)}"


# By its seed-0 screen (session 20, runs/screen/e2e_r1, seeds 9000+): target 300 585, mean 585,
# 10/10 (drift share 0.115); 340 589, 9/10.
TOP_PICKED = 300


def top_row(seed: int, targets=(TOP_PICKED,), name: str = "DriftModel_e2e_r{n}_top_s{seed}",
            n: int = 1):
    hold, cooldown = dt.MACRO
    return [f"{name.format(seed=seed, t=t, n=n)}=dt:{top_workdir(seed, n)}#target={t}"
            f"#hold={hold}#cooldown={cooldown}" for t in targets]


def _top_lane() -> list[dict]:
    """Each seed's round-1 model on the best TOP_FRACTION of its round 1's laps; seed 0's
    screen beside round 1 picks the target, then each seed's protocol row."""
    out = []
    for seed in SEEDS:
        base = train(1, seed, LANE)
        out.append(dict(base, name=top_workdir(seed).rsplit("/", 1)[-1], workdir=top_workdir(seed),
                        args=[*(a for a in base["args"] if not a.startswith("--config.init_from=")),
                              f"--config.init_from={learner(1, seed)}",
                              f"--config.data.top_fraction={TOP_FRACTION}",
                              f"--config.train.steps={TOP_STEPS}"]))
        if seed == 0:
            rows = [*controllers(1, 0, LANE, TARGETS),
                    *top_row(0, TARGETS, "DriftModel_e2e_r1_top_t{t}")]
            out.append(_screen("screen_e2e_r1_top", rows, "runs/screen/e2e_r1"))  # beside round 1
        out.append(s.evaluation(f"eval_e2e_r1_top{_suffix(seed)}", ["coach_macro", *top_row(seed)]))
    for n in range(2, TOP_ROUNDS + 1):
        out += _collections(("t2m", "t2x"), n)
        base = train(1, 0, LANE)
        data = ",".join([stores(1, 0, LANE)] + [f"{paths.DAGGER_DATA}/{lane}_r{r}"
                                                 for r in range(2, n + 1) for lane in ("t2m", "t2x")])
        out.append(dict(base, name=top_workdir(0, n).rsplit("/", 1)[-1], workdir=top_workdir(0, n),
                        args=[*(a for a in base["args"]
                                if not a.startswith(("--config.init_from=", "--config.data.store="))),
                              f"--config.data.store={data}",
                              f"--config.init_from={top_workdir(0, n - 1)}",
                              f"--config.data.top_fraction={TOP_FRACTION}",
                              f"--config.train.steps={TOP_STEPS}"]))
        rows = [row for r in (n - 1, n)
                for row in top_row(0, TARGETS, "DriftModel_e2e_r{n}_top_t{t}", r)]
        out.append(_screen(f"screen_e2e_r{n}_top", rows, "runs/screen/e2e_r1"))
    return out


def _drift_label_lane() -> list[dict]:
    """The drift-label variant's rounds 2.. (seed 0): its own rollouts, its training on all
    rounds' data, a screen beside its round before; no protocol row until a screen says so."""
    out = []
    for n in range(2, DRIFT_LABEL_ROUNDS + 1):
        out += _collections(("d2m", "d2x"), n)
        out.append(train(n, 0, DRIFT_LABEL))
        before, now = (controllers(r, 0, DRIFT_LABEL, TARGETS) for r in (n - 1, n))
        out.append(_screen(f"screen_e2e_r{n}_drift", [*before, *now], f"runs/screen/e2e_r{n}_drift"))
    return out


def _other_lane(family: str, seed: int) -> list[dict]:
    """A family's round 0 for one training seed (e2e_macro_shipped's stages, its screen and
    protocol rows), then its rounds with the lane's labels; the FullModel's seed 0 screens
    each round's targets, the behaviour-cloning control has none to screen."""
    out = e2e_macro_shipped._family(family, [seed])
    for n in range(1, ROUNDS + 1):
        out += _collections(FAMILIES[family][0], n, seed)
        out.append(train(n, seed, LANE, family))
        if seed == 0 and family == "full":
            out.append(screen(n, family, (LANE,)))
        out.append(s.evaluation(f"eval_{family}_e2e_r{n}{_suffix(seed)}",
                                ["coach_macro", row(n, seed, LANE, family)]))
    return out
