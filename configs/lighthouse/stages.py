"""The stages of the lighthouse experiments, grouped into lanes that experiment files combine
(closed_loop.py: all of them; planner_dagger.py and dt_online.py: one lane each, which can run
side by side: jaxkart.experiment locks each stage, so a shared stage runs once)."""

from configs.lighthouse import dt, paths, planner

PLANNER_ROUNDS = 5
DT_ROUNDS = 2
EXPLORE_ROUNDS = 3
EVAL_RUNS = 20
EVAL_OUT = f"{paths.CLOSED}/eval"  # one evaluation directory: every row the same seeds
DT_TARGET = 285.0  # the DriftModels' evaluation target (sessions 3-6: their best)


def base():
    """Round 0: the coach's data, the encoder, the planner (the offline recipe)."""
    return [
        dict(name="collect_paper", run="collect", config="configs/collect_paper.py"),
        dict(name="collect_nodrift", run="collect", config="configs/collect_nodrift.py"),
        dict(name="ae", run="train", config="configs/lighthouse/ae.py",
             workdir=f"{paths.RUNS}/ae_rgb"),
        dict(name="planner_mse", run="train", config="configs/lighthouse/planner.py:mse",
             workdir=f"{paths.RUNS}/planner"),
        dict(name="planner_r0", run="train", config="configs/lighthouse/planner.py:steer",
             workdir=planner.workdir(0)),
    ]


def evaluation(name: str, controllers: list[str]) -> dict:
    """An evaluation stage in the shared directory (a rerun plays only the new controllers)."""
    return dict(name=name, run="evaluate",
                args=["--controllers", ",".join(["coach", "coach_drift", "ai", *controllers]),
                      "--runs", str(EVAL_RUNS), "--out", EVAL_OUT])


def planner_rows(n: int) -> list[str]:
    return [f"Planner_r{r}=planner:{planner.workdir(r)}" for r in range(n + 1)]


def dt_rows(n: int) -> list[str]:
    out = [f"DriftModel_r0=dt:{dt.workdir(0)}#target={DT_TARGET:g}"]
    for r in range(1, n + 1):
        out += [f"DriftModel_r{r}=dt:{dt.workdir(r)}#target={DT_TARGET:g}",
                f"DriftModel_r{r}_expert=dt:{dt.workdir(r, 'expert')}#target={DT_TARGET:g}"]
    return out


def explore_rows(n: int) -> list[str]:
    """Rows named <Family>_r<N>_<variant>, as jaxkart.rounds_report groups them."""
    out = [f"DriftModel_r1_explore_exec=dt:{dt.explore_workdir(1, 'executed')}"
           f"#target={DT_TARGET:g}",
           f"DriftModel_r1_top25=dt:{paths.CLOSED}/drift_top25#target={DT_TARGET:g}"]
    return out + [f"DriftModel_r{r}_explore=dt:{dt.explore_workdir(r)}#target={DT_TARGET:g}"
                  for r in range(1, n + 1)]


NODRIFT_ROUNDS = 4
HOLD_TARGET = 360.0  # the drift-hold DriftModels' target: the best return of their data
HOLD_ROUNDS = 2


def hold_rows(n: int) -> list[str]:
    """The drift-hold lane's rows, round 0 to n; their drift sampled (#drift_sample=1)."""
    return [f"DriftModel_r{r}_hold=dt:{dt.hold_workdir(r)}#target={HOLD_TARGET:g}#drift_sample=1"
            for r in range(n + 1)]


def hold_lane():
    """The drift coach with drift-hold exploration (configs/collect_drift_hold.py: held drifts
    earn the game's skid bonus, which the coach's own never do), the shipped DriftModel trained
    on with its true returns (dt.py:drift_hold), then the Online DT's rounds: it drives with
    its drift sampled, its episodes join the data, training continues."""
    out = [dict(name="collect_drift_hold", run="collect", config="configs/collect_drift_hold.py"),
           dict(name="drift_hold", run="train", config="configs/lighthouse/dt.py:drift_hold",
                workdir=dt.hold_workdir(0)),
           evaluation("eval_hold_r0", hold_rows(0))]
    for n in range(1, HOLD_ROUNDS + 1):
        out += [dict(name=f"collect_dth_r{n}", run="collect",
                     config=f"configs/lighthouse/dagger_collect.py:dth{n}"),
                dict(name=f"drift_hold{n}", run="train",
                     config=f"configs/lighthouse/dt.py:drift_hold{n}",
                     workdir=dt.hold_workdir(n)),
                evaluation(f"eval_hold_r{n}", hold_rows(n))]
    return out


MACRO_ROUNDS = 2
MACRO_SEEDS = (0, 1, 2)


MACRO_THRESHOLD = -2.0  # drift when the logit exceeds it: chosen by a screen (seeds 9000+)


def macro_rows(n: int, seed: int = 0, family: str = "drift") -> list[str]:
    """The drift-macro lane's rows of one model family and training seed, round 0 to n, each
    driving with the drift macro dt.MACRO at the drift-hold target: drifting when the logit
    exceeds 0, and (_l2) when it exceeds MACRO_THRESHOLD."""
    hold, cooldown = dt.MACRO
    suffix = f"_s{seed}" if seed else ""
    model = {"drift": "DriftModel", "full": "FullModel"}[family]
    out = []
    for r in range(n + 1):
        spec = (f"dt:{dt.macro_workdir(r, seed, family)}#target={HOLD_TARGET:g}"
                f"#hold={hold}#cooldown={cooldown}")
        out += [f"{model}_r{r}_macro{suffix}={spec}",
                f"{model}_r{r}_macro_l2{suffix}={spec}#drift_threshold={MACRO_THRESHOLD:g}"]
    return out


def macro_lane(seed: int = 0, rounds: int = MACRO_ROUNDS, family: str = "drift"):
    """The drift macro: a DriftModel (family "full": a FullModel) trained on both drift-hold
    sets (the first, and the one focused on the hold lengths whose laps were fast:
    configs/collect_hold_focus.py) drives with each drift it starts held, then a cooldown, as
    the coach's were (dt.MACRO); then the Online DT's rounds, its own macro laps joining the
    data with their true returns. One training seed's lane (seed > 0: its own rollouts and
    models, _sS)."""
    suffix = f"_s{seed}" if seed else ""
    lane = dt.MACRO_LANES[family]
    out = [dict(name="collect_drift_hold", run="collect", config="configs/collect_drift_hold.py"),
           dict(name="collect_hold_focus", run="collect", config="configs/collect_hold_focus.py"),
           dict(name=f"{family}_macro{suffix}", run="train",
                config=f"configs/lighthouse/dt.py:{family}_macro{suffix}",
                workdir=dt.macro_workdir(0, seed, family)),
           evaluation(f"eval_{lane}_r0{suffix}", macro_rows(0, seed, family))]
    for n in range(1, rounds + 1):
        out += [dict(name=f"collect_{lane}_r{n}{suffix}", run="collect",
                     config=f"configs/lighthouse/dagger_collect.py:{lane}{n}{suffix}"),
                dict(name=f"{family}_macro{n}{suffix}", run="train",
                     config=f"configs/lighthouse/dt.py:{family}_macro{n}{suffix}",
                     workdir=dt.macro_workdir(n, seed, family))]
        rows = macro_rows(n, seed, family)
        if n == 1 and family == "drift" and seed == 0:  # the labels' control: DAgger's
            out.append(dict(name="drift_macro1_expert", run="train",
                            config="configs/lighthouse/dt.py:drift_macro1_expert",
                            workdir=f"{dt.macro_workdir(1)}_expert"))
            rows = rows + [macro_expert_row()]
        out.append(evaluation(f"eval_{lane}_r{n}{suffix}", rows))
    return out


def macro_fixed_row() -> str:
    hold, cooldown = dt.MACRO
    return (f"DriftModel_r0_macro_fixed=dt:{paths.CLOSED}/drift_macro_fixed"
            f"#target={HOLD_TARGET:g}#hold={hold}#cooldown={cooldown}")


def macro_fixed_stages():
    """The coach's laps with the macro itself (configs/collect_hold_macro.py), and drift_macro
    trained on them (dt.py:drift_macro_fixed)."""
    return [dict(name="collect_hold_macro", run="collect", config="configs/collect_hold_macro.py"),
            dict(name="drift_macro_fixed", run="train",
                 config="configs/lighthouse/dt.py:drift_macro_fixed",
                 workdir=f"{paths.CLOSED}/drift_macro_fixed"),
            evaluation("eval_macro_fixed", [macro_fixed_row()])]


def macro_expert_row() -> str:
    hold, cooldown = dt.MACRO
    return (f"DriftModel_r1_macro_expert=dt:{dt.macro_workdir(1)}_expert"
            f"#target={HOLD_TARGET:g}#hold={hold}#cooldown={cooldown}")


FINAL_SEEDS = (0, 1, 2)


def recipe_row(family: str, recipe: str, seed: int, name: str | None = None,
               from_aim: bool = False) -> str:
    """A macro recipe's row (dt.RECIPES) of a family (dt.FINAL_FAMILIES) and training seed:
    <DriftModel|FullModel|BC>_<name or recipe>_s<S>, driving with the drift macro at the
    drift-hold target; from_aim: its drifts started by the coach's rule on its predicted aim
    point (a recipe with an aim head), the row <...>_<name or recipe>rule_s<S>."""
    hold, cooldown = dt.MACRO
    return (f"{dt.FINAL_ROWS[family]}_{name or recipe}{'rule' if from_aim else ''}_s{seed}="
            f"dt:{dt.recipe_workdir(family, recipe, seed)}"
            f"#target={HOLD_TARGET:g}" + ("#drift_from_aim=1" if from_aim else "")
            + f"#hold={hold}#cooldown={cooldown}")


def final_row(family: str, seed: int) -> str:
    """Session 14's final rows, <DriftModel|FullModel|BC>_final14_sS: the macro lane's round 0
    (dt.final_workdir), driving with the drift macro at the drift-hold target. (They carried
    the issue's _final_sS names until session 27's recipe, e2e_top.py's ss round, took them.)"""
    hold, cooldown = dt.MACRO
    return (f"{dt.FINAL_ROWS[family]}_final14_s{seed}=dt:{dt.final_workdir(family, seed)}"
            f"#target={HOLD_TARGET:g}#hold={hold}#cooldown={cooldown}")


def recipe_lane():
    """The other macro recipes (dt.py:<family>_<recipe>_sS), measured on the DriftModel of
    seed 0: the coach's laps driven with the drift macro (configs/collect_hold_macro.py, and
    from perturbed starts: collect_hold_macro_start.py), ("onset") all four hold sets with
    the drift loss as the macro's decision, and ("aim") the first with an aim head, played
    with its own drift output and with its drifts from its predicted aim point; each beside
    the coach with the macro itself (coach_macro, a reference line)."""
    out = [dict(name="collect_drift_hold", run="collect", config="configs/collect_drift_hold.py"),
           dict(name="collect_hold_focus", run="collect", config="configs/collect_hold_focus.py"),
           dict(name="collect_hold_macro", run="collect", config="configs/collect_hold_macro.py"),
           dict(name="collect_hold_macro_start", run="collect",
                config="configs/collect_hold_macro_start.py")]
    for recipe in dt.RECIPES:
        out += [dict(name=f"drift_{recipe}_s0", run="train",
                     config=f"configs/lighthouse/dt.py:drift_{recipe}_s0",
                     workdir=dt.recipe_workdir("drift", recipe, 0)),
                evaluation(f"eval_drift_{recipe}_s0",
                           ["coach_macro", *_recipe_rows("drift", recipe, 0)])]
    return out


def _recipe_rows(family: str, recipe: str, seed: int) -> list[str]:
    """A recipe's rows: its own drift output, and with an aim head its drifts from the aim."""
    return [recipe_row(family, recipe, seed)] + (
        [recipe_row(family, recipe, seed, from_aim=True)] if dt.RECIPES[recipe][2] else [])


def final_lane(seeds=FINAL_SEEDS):
    """The final recipe, the macro lane's round 0 (dt.py:<drift|full|bc>_macro[_sS]), for the
    DriftModel, the FullModel and its behaviour-cloning control, each training seed in turn
    (the DriftModels' first), each model evaluated as it is done, under the final rows' names,
    beside the coach with the macro itself (coach_macro, a reference line)."""
    out = [dict(name="collect_drift_hold", run="collect", config="configs/collect_drift_hold.py"),
           dict(name="collect_hold_focus", run="collect", config="configs/collect_hold_focus.py")]
    order = [("drift", seed) for seed in seeds] + [
        (family, seed) for seed in seeds for family in ("bc", "full")]
    for family, seed in order:
        suffix = f"_s{seed}" if seed else ""
        out += [dict(name=f"{family}_macro{suffix}", run="train",
                     config=f"configs/lighthouse/dt.py:{family}_macro{suffix}",
                     workdir=dt.final_workdir(family, seed)),
                evaluation(f"eval_{family}_final_s{seed}", ["coach_macro", final_row(family, seed)])]
    return out


def final_rows(seeds=FINAL_SEEDS) -> list[str]:
    return ([row for recipe in dt.RECIPES for row in _recipe_rows("drift", recipe, 0)]
            + [final_row(family, seed) for family in dt.FINAL_FAMILIES for seed in seeds])


def nodrift_rows(n: int, bc: bool = False) -> list[str]:
    """The no-drift exploring lane's rows, round 0 (the offline NoDriftModel) to n (bc: its
    behaviour-cloning control's, NoDriftBC_r<N>...)."""
    family = "NoDriftBC" if bc else "NoDriftModel"
    return [f"{family}_r{r}" + ("_explore" if r else "")
            + f"=dt:{dt.nodrift_workdir(r, bc)}#target={DT_TARGET:g}" for r in range(n + 1)]


def nodrift_explore_lane(bc: bool = False):
    """The exploring lane's recipe for the NoDriftModel (steer only, the no-drift coach's
    data): it drives with correlated steering noise at the exploring targets, the no-drift coach
    labels every step, training continues on the coach's steer (dagger_collect.py:ndxN,
    dt.py:nodrift_xN). Its encoder is the shipped DT's (the round-0 planner's), frozen. Its data:
    collect_nodrift (base()). bc: its behaviour-cloning control (no return inputs), the same
    recipe and rounds on its own rollouts."""
    model, lane = ("nodrift_bc_x", "ndb") if bc else ("nodrift_x", "ndx")
    out = [dict(name=f"{model}0", run="train", config=f"configs/lighthouse/dt.py:{model}0",
                workdir=dt.nodrift_workdir(0, bc)),
           evaluation(f"eval_{lane}_r0", nodrift_rows(0, bc))]
    for n in range(1, NODRIFT_ROUNDS + 1):
        out += [dict(name=f"collect_{lane}_r{n}", run="collect",
                     config=f"configs/lighthouse/dagger_collect.py:{lane}{n}"),
                dict(name=f"{model}{n}", run="train",
                     config=f"configs/lighthouse/dt.py:{model}{n}",
                     workdir=dt.nodrift_workdir(n, bc)),
                evaluation(f"eval_{lane}_r{n}", nodrift_rows(n, bc))]
    return out


def report():
    """Every row of the lanes in one table (plays nothing new once the lanes are done)."""
    return evaluation("eval_all", planner_rows(PLANNER_ROUNDS) + dt_rows(DT_ROUNDS)
                      + explore_rows(EXPLORE_ROUNDS) + nodrift_rows(NODRIFT_ROUNDS)
                      + nodrift_rows(NODRIFT_ROUNDS, bc=True) + hold_rows(HOLD_ROUNDS)
                      + [r for family in ("drift", "full") for seed in MACRO_SEEDS
                         for r in macro_rows(MACRO_ROUNDS, seed, family)]
                      + [macro_expert_row(), macro_fixed_row(), "coach_macro"]
                      + final_rows())


def planner_lane():
    """DAgger for the image planner: it drives (mixed with the coach), the coach labels every
    frame with the exact aim point, the data aggregates, the planner retrains."""
    rows = planner_rows
    out = [evaluation("eval_planner_r0", rows(0))]
    for n in range(1, PLANNER_ROUNDS + 1):
        out += [
            dict(name=f"collect_planner_r{n}", run="collect",
                 config=f"configs/lighthouse/dagger_collect.py:planner{n}"),
            dict(name=f"planner_r{n}", run="train",
                 config=f"configs/lighthouse/planner.py:dagger{n}", workdir=planner.workdir(n)),
            evaluation(f"eval_planner_r{n}", rows(n)),
        ]
    return out


def dt_lane():
    """The DriftModel offline (round 0), then the Online DT's rounds: it drives at several
    targets, its episodes join the data with their true returns, training continues; beside
    it the same rounds trained on the coach's labels (drift_rN_expert)."""
    rows = dt_rows
    out = [
        dict(name="nodrift", run="train", config="configs/lighthouse/dt.py:nodrift",
             workdir=f"{paths.RUNS}/nodrift"),
        dict(name="drift_r0", run="train", config="configs/lighthouse/dt.py:drift_k60",
             workdir=dt.workdir(0)),
        evaluation("eval_dt_r0", rows(0)),
    ]
    for n in range(1, DT_ROUNDS + 1):
        out += [
            dict(name=f"collect_dt_r{n}", run="collect",
                 config=f"configs/lighthouse/dagger_collect.py:dt{n}"),
            dict(name=f"drift_r{n}", run="train", config=f"configs/lighthouse/dt.py:drift_r{n}",
                 workdir=dt.workdir(n)),
            dict(name=f"drift_r{n}_expert", run="train",
                 config=f"configs/lighthouse/dt.py:drift_r{n}_expert",
                 workdir=dt.workdir(n, "expert")),
            evaluation(f"eval_dt_r{n}", rows(n)),
        ]
    return out


def dt_explore_lane():
    """The Online DT's rounds with exploration: from the offline DriftModel, the lane's latest
    model drives with correlated steering noise at targets up to above the data's best; its
    episodes join the data with their true returns-to-go and the coach's steer as the target
    (the best tenth by return counting three times), and training continues from it. Beside
    round 1: the same data with the executed actions as targets, and self-imitation of the
    coach's fastest quarter."""
    out = []
    for n in range(1, EXPLORE_ROUNDS + 1):
        out.append(dict(name=f"collect_dtx_r{n}", run="collect",
                        config=f"configs/lighthouse/dagger_collect.py:dtx{n}"))
        if n == 1:
            out += [dict(name="drift_x1", run="train", config="configs/lighthouse/dt.py:drift_x1",
                         workdir=dt.explore_workdir(1, "executed")),
                    dict(name="drift_top25", run="train",
                         config="configs/lighthouse/dt.py:drift_top25",
                         workdir=f"{paths.CLOSED}/drift_top25")]
        out += [dict(name=f"drift_x{n}_steer", run="train",
                     config=f"configs/lighthouse/dt.py:drift_x{n}_steer",
                     workdir=dt.explore_workdir(n)),
                evaluation(f"eval_dt_x{n}", explore_rows(n))]
    return out
