"""Stage: the Decision Transformers of the lighthouse experiment, their encoder the round-0
planner's (frozen, its embeddings cached once for all runs).

    python train.py --config configs/lighthouse/dt.py:nodrift --workdir runs/paper/nodrift
    python train.py --config configs/lighthouse/dt.py:drift_k60 --workdir runs/paper/drift_k60
    python train.py --config configs/lighthouse/dt.py:drift_r1 --workdir runs/closed_loop/drift_r1
    python train.py --config configs/lighthouse/dt.py:drift_r1_expert ...

"nodrift": the NoDriftModel (steer only) on the no-drift set, K=20 windows, 800 steps.
"drift_k60": the DriftModel (steer + drift) from NoDrift's best on all data, K=60, 3000 steps.
"drift_rN": closed-loop round N (the Online DT's way): 800 more steps from round N-1's model
on the coach's data and the DT's own episodes of rounds 1..N, with their true rewards and
returns-to-go. "drift_rN_expert": the same, but on the DT's episodes the targets are the
coach's labels (DAgger's way); the context keeps the executed actions.
"drift_xN_steer": the exploring lane's round N: 800 more steps from that lane's round N-1
(round 0: drift_k60) on the coach's data and the lane's explored episodes
(dagger_collect.py:dtxN) with their true returns-to-go, the steer target the coach's label
(DAgger's recovery), the drift the executed one; the best tenth of the training episodes by
return counts three times (the Online DT's buffer keeps the best trajectories).
"drift_xN": the same with the executed (noisy) actions as targets (measured once, round 1).
"drift_awN": 800 more steps from the exploring lane's round N on the same data, the executed
actions as targets, each step's loss weighted by its advantage over the next 80 m (how much
sooner than the data's median there it covered them; data.advantage_horizon).
"drift_sN": the soft-steering lane's round N: 800 more steps from its round N-1 (round 0: the
exploring lane's round 3) on the coach's data and the lane's episodes (dagger_collect.py:dtsN,
the DT's own steer scaled per episode), the executed actions as targets, the best tenth by
return counting three times.
"nodrift_xN": the no-drift exploring lane's round N (N=0: the NoDriftModel's recipe, the
encoder the shipped DT's, which is the round-0 planner's, frozen): 800 more steps from round
N-1 on the no-drift coach's data and the lane's explored episodes (dagger_collect.py:ndxN),
the no-drift coach's steer as the target, the best tenth by return counting three times (the
exploring lane's recipe for the steer-only model).
"nodrift_bc_xN": its behaviour-cloning control: the same network, data recipe and rounds (its
own rollouts, dagger_collect.py:ndbN) with every return-to-go input zero
(model.condition_on_return=False), so that the two lanes say what return conditioning adds.
"drift_hold": the shipped DriftModel trained 1500 more steps on the drift coach's episodes with
drift-hold exploration (configs/collect_drift_hold.py: its drifts held long enough to earn the
game's skid bonus), their true returns-to-go and executed actions, the best tenth by return
counting three times: return conditioning to pick the held drifts that pay.
"drift_hold_hidden": the same with the drift flag left out of the action inputs
(model.hidden_action_inputs): a DT that sees its own drift flag copies it and never lets go of
a drift (measured), so this one must tell a drift from the frames and velocities.
"drift_holdN": the drift-hold lane's round N (the Online DT's way): 800 more steps from round
N-1 on the drift-hold data and the lane's own stochastic rollouts of rounds 1..N
(dagger_collect.py:dthN), their executed actions and true returns-to-go, the best tenth by
return counting three times.
"drift_macro" (and "drift_macro_sS", training seed S): the shipped DriftModel trained 2000
more steps on both drift-hold sets (configs/collect_drift_hold.py and collect_hold_focus.py),
their executed actions and true returns-to-go, the best tenth by return counting three times.
It drives with the drift macro (evaluation "#hold=H#cooldown=C", controllers.DriftHold): each
drift it starts is held H steps, then none for C, as the data's coach held its drifts; so its
drift output only chooses when a drift starts.
"drift_macroN" (and "drift_macroN_sS"): the macro lane's round N: 800 more steps from round N-1
(of the same seed) on both drift-hold sets and the lane's own rollouts of rounds 1..N
(dagger_collect.py:dtmN), their executed actions and true returns-to-go (the Online DT's way),
the best tenth counting three times. "drift_macroN_expert": the same with the coach's labels as
the rollouts' targets (DAgger's way; the context keeps the executed actions): its steer, and its
own drift decision without the hold, meant to teach where a drift starts (measured in round 1:
3 of 20 laps finished, though it drifts no more often than before).
"drift_macro_fixed": 600 more steps from drift_macro on the coach's laps driven with the macro
itself (configs/collect_hold_macro.py: every drift held 16 steps, then 6 without), the best
tenth counting three times: the data then shows the DT the one style it drives with.
"<family>_<recipe>_sS" (family drift, full or bc; training seed S): the macro recipes
(RECIPES). The shipped DriftModel trained 2000 more steps on drift-hold data, their executed
actions and true returns-to-go, the best tenth by return counting three times; config.seed =
data.shuffle_seed = S. "start": the coach's laps driven with the drift macro itself
(configs/collect_hold_macro.py and collect_hold_macro_start.py, the same from the protocol's
kind of perturbed start). "onset": all four hold sets, the drift loss as the macro's decision
(data.drift_onset_weight: the steps a hold or cooldown dictated weigh 0, each onset
ONSET_WEIGHT), so the random cooldowns of the first two sets no longer teach the DT to skip a
drift. "full": the FullModel (its acceleration learned as well); "bc": its behaviour-cloning
control, the same network, data, steps and seed with every return input zero
(model.condition_on_return=False). All drive with the macro (dt.MACRO). Neither beat
drift_macro (session 14, docs/closed_loop.md). "aim": "start" with an aim head (model.aim_head:
the DT learns each step's exact aim point too, as an auxiliary target), so that it may start
its drifts by the coach's rule on the aim point it predicts (#drift_from_aim=1): the
heuristic's own input for its onsets, which the drift output did not learn from the frames.
"full_macro[N][_sS]": the same for the FullModel (its acceleration learned as well; the
rollouts of its rounds: dagger_collect.py:ftmN). "bc_macro[_sS]": the FullModel's
behaviour-cloning control, round 0 only: the same network, data, steps and seed with every
return input zero (model.condition_on_return=False). Round 0 of the three is the final recipe
(final_workdir; rows <DriftModel|FullModel|BC>_final_sS).
"drift_top25": 800 more steps from drift_k60 on the best quarter of the coach's episodes by
return (self-imitation of the fastest laps, returns-to-go kept).
"""

from configs import drift, nodrift
from configs.lighthouse import paths, planner
from jaxkart import controllers

DT = dict(model__frozen_encoder=True, data__window="sliding", model__context_length=20,
          data__batch_size=32, optim__learning_rate=3e-4, optim__warmup_steps=100,
          optim__schedule="cosine", optim__end_learning_rate_fraction=0.1, train__steps=800,
          train__eval_every=200, train__checkpoint_every=200, train__max_eval_batches=40,
          train__progress_bar=False, embedding_cache=f"{paths.RUNS}/embeddings")


def workdir(round_: int, labels: str = "executed") -> str:
    if round_ == 0:
        return f"{paths.RUNS}/drift_k60"
    return f"{paths.CLOSED}/drift_r{round_}" + ("_expert" if labels != "executed" else "")


def explore_workdir(round_: int, labels: str = "expert_steer") -> str:
    """The exploring lane's model of a round (0: the offline DriftModel)."""
    if round_ == 0:
        return f"{paths.RUNS}/drift_k60"
    return f"{paths.CLOSED}/drift_x{round_}" + ("" if labels == "executed" else "_steer")


SHIPPED = "results/lighthouse/model"  # the shipped DT (its encoder: the round-0 planner's)
HOLD_WORKDIR = f"{paths.CLOSED}/drift_hold"


def hold_workdir(round_: int) -> str:
    """The drift-hold lane's DriftModel of a round (0: drift_hold, from the coach's data)."""
    return HOLD_WORKDIR if round_ == 0 else f"{HOLD_WORKDIR}_r{round_}"


MACRO = controllers.DRIFT_MACRO  # the drift macro the drift_macro models drive with: (hold, cooldown) steps


MACRO_LANES = {"drift": "dtm", "full": "ftm"}  # the macro lanes' rollout stores, per family


def macro_workdir(round_: int, seed: int = 0, family: str = "drift") -> str:
    """The drift-macro lane's model of a round and training seed (family "drift": the
    DriftModel; "full": the FullModel, its acceleration learned too)."""
    return (f"{paths.CLOSED}/{family}_macro" + (f"_r{round_}" if round_ else "")
            + (f"_s{seed}" if seed else ""))


def final_workdir(family: str, seed: int) -> str:
    """The final recipe's model of a family (FINAL_FAMILIES) and training seed: the macro
    lane's round 0 (drift_macro, full_macro, bc_macro [_sS])."""
    return macro_workdir(0, seed, family)


FINAL_FAMILIES = ("drift", "full", "bc")  # the recipes' models: DriftModel, FullModel, BC
FINAL_ROWS = {"drift": "DriftModel", "full": "FullModel", "bc": "BC"}
ONSET_WEIGHT = 5.0  # data.drift_onset_weight of the "onset" recipe
# The macro recipes (stage <family>_<recipe>_sS): the stores, the drift onset weight (0: off),
# and whether the DT learns the exact aim point too (model.aim_head).
RECIPES = {
    "start": ((paths.HOLD_MACRO, paths.HOLD_START), 0.0, False),
    "onset": ((paths.HOLD, paths.HOLD_FOCUS, paths.HOLD_MACRO, paths.HOLD_START), ONSET_WEIGHT,
              False),
    "aim": ((paths.HOLD_MACRO, paths.HOLD_START), 0.0, True),
}


def recipe_workdir(family: str, recipe: str, seed: int) -> str:
    """A macro recipe's model of a family (FINAL_FAMILIES) and training seed."""
    return f"{paths.CLOSED}/{family}_{recipe}_s{seed}"


def seeded(arg: str) -> tuple[str, int]:
    """"drift_macro2_s1" -> ("drift_macro2", 1); no "_sS": seed 0."""
    name, sep, seed = arg.rpartition("_s")
    return (name, int(seed)) if sep and seed.isdigit() else (arg, 0)


def nodrift_workdir(round_: int, bc: bool = False) -> str:
    """The no-drift exploring lane's model of a round (0: its offline NoDriftModel); bc: its
    behaviour-cloning control's."""
    return f"{paths.CLOSED}/nodrift{'_bc' if bc else ''}_x{round_}"


SOFT_FROM = 3  # the soft-steering lane starts from the exploring lane's model of this round


def soft_workdir(round_: int) -> str:
    """The soft-steering lane's model of a round (0: the exploring lane's last)."""
    if round_ == 0:
        return explore_workdir(SOFT_FROM)
    return f"{paths.CLOSED}/drift_s{round_}"


def _stores(lane: str, n: int, coach: list[str] | None = None, seed: int = 0) -> str:
    """The coach's data (default: both sets) and a closed-loop lane's episodes of rounds 1..n
    (data/closed_loop; a training seed S > 0 has its own: <lane>_r<N>_s<S>)."""
    suffix = f"_s{seed}" if seed else ""
    return ",".join((coach or [paths.PAPER, paths.NODRIFT])
                    + [f"{paths.DAGGER_DATA}/{lane}_r{r}{suffix}" for r in range(1, n + 1)])


def get_config(arg="drift_k60"):
    if arg == "nodrift":
        return paths.set_fields(nodrift.get_config(), data__store=paths.NODRIFT,
                                init_encoder_from=planner.workdir(0), **DT)
    if arg.startswith(("nodrift_x", "nodrift_bc_x")):
        bc = arg.startswith("nodrift_bc_x")
        n = int(arg.rpartition("_x")[2])
        config = paths.set_fields(nodrift.get_config(), model__condition_on_return=not bc, **DT)
        if n == 0:
            return paths.set_fields(config, data__store=paths.NODRIFT,
                                    init_encoder_from=SHIPPED)
        return paths.set_fields(config, data__store=_stores("ndb" if bc else "ndx", n,
                                                            [paths.NODRIFT]),
                                init_from=nodrift_workdir(n - 1, bc), data__action_labels="expert",
                                data__upweight_fraction=0.1, data__upweight=3)
    config = paths.set_fields(drift.get_config(), data__store=f"{paths.PAPER},{paths.NODRIFT}",
                              **dict(DT, model__context_length=60))
    name, seed = seeded(arg)
    family, _, recipe = name.partition("_")
    if family in FINAL_FAMILIES and recipe in RECIPES:
        stores, onset_weight, aim_head = RECIPES[recipe]
        config = paths.set_fields(config, seed=seed, data__shuffle_seed=seed,
                                  data__store=",".join(stores), init_from=SHIPPED,
                                  train__steps=2000, data__upweight_fraction=0.1,
                                  data__upweight=3, data__drift_onset_weight=onset_weight,
                                  model__aim_head=aim_head)
        if family in ("full", "bc"):  # the FullModel: its acceleration learned too
            config.model.predict = ("steer", "acceleration", "drift")
        if family == "bc":
            config.model.condition_on_return = False
        return config
    if arg == "drift_k60":
        return paths.set_fields(config, init_from=f"{paths.RUNS}/nodrift", train__steps=3000)
    if arg.startswith("drift_x"):
        name = arg[len("drift_x"):]
        labels = "expert_steer" if name.endswith("_steer") else "executed"
        n = int(name.removesuffix("_steer"))
        return paths.set_fields(config, data__store=_stores("dtx", n),
                                init_from=explore_workdir(n - 1, labels),
                                data__action_labels=labels, data__upweight_fraction=0.1,
                                data__upweight=3)
    if arg.startswith("drift_s"):  # drift_s<N>: the soft-steering lane's round N
        n = int(arg[len("drift_s"):])
        return paths.set_fields(config, data__store=_stores("dts", n),
                                init_from=soft_workdir(n - 1), data__action_labels="executed",
                                data__upweight_fraction=0.1, data__upweight=3)
    if arg.startswith("drift_aw"):  # drift_aw<N>: from the exploring lane's round N
        n = int(arg[len("drift_aw"):])
        return paths.set_fields(config, data__store=_stores("dtx", n),
                                init_from=explore_workdir(n), data__action_labels="executed",
                                data__advantage_horizon=80.0, data__advantage_beta=2.0)
    if arg in ("drift_hold", "drift_hold_hidden"):
        config = paths.set_fields(config, data__store=paths.HOLD, init_from=SHIPPED,
                                  train__steps=1500, data__upweight_fraction=0.1,
                                  data__upweight=3)
        if arg == "drift_hold_hidden":
            config.model.hidden_action_inputs = ("drift",)
        return config
    if arg.startswith("drift_hold") and arg[len("drift_hold"):].isdigit():
        n = int(arg[len("drift_hold"):])
        return paths.set_fields(config, data__store=_stores("dth", n, [paths.HOLD]),
                                init_from=hold_workdir(n - 1), data__upweight_fraction=0.1,
                                data__upweight=3)
    if arg == "drift_macro_fixed":
        return paths.set_fields(config, data__store=paths.HOLD_MACRO, init_from=macro_workdir(0),
                                train__steps=600, data__upweight_fraction=0.1, data__upweight=3)
    if arg.startswith(("drift_macro", "full_macro", "bc_macro")):
        family = arg.split("_")[0]
        name, seed = seeded(arg)
        expert = name.endswith("_expert")
        rest = name.removesuffix("_expert")[len(f"{family}_macro"):]
        if (rest and not rest.isdigit()) or (expert and not rest) or (family == "bc" and rest):
            raise ValueError(f"unknown DT stage {arg!r}: drift_macro[N[_expert]][_sS], "
                             f"full_macro[N[_expert]][_sS] or bc_macro[_sS]")
        n = int(rest or 0)
        config = paths.set_fields(config, seed=seed, data__shuffle_seed=seed,
                                  data__upweight_fraction=0.1, data__upweight=3)
        if family in ("full", "bc"):  # the FullModel: its acceleration learned too
            config.model.predict = ("steer", "acceleration", "drift")
        if family == "bc":  # its behaviour-cloning control: every return input zero
            config.model.condition_on_return = False
        if n == 0:
            return paths.set_fields(config, data__store=f"{paths.HOLD},{paths.HOLD_FOCUS}",
                                    init_from=SHIPPED, train__steps=2000)
        return paths.set_fields(config, data__store=_stores(MACRO_LANES[family], n,
                                                            [paths.HOLD, paths.HOLD_FOCUS],
                                                            seed),
                                init_from=macro_workdir(n - 1, seed, family),
                                data__action_labels="expert" if expert else "executed")
    if arg == "drift_top25":
        return paths.set_fields(config, init_from=explore_workdir(0), data__top_fraction=0.25)
    if arg.startswith("drift_r"):
        name = arg[len("drift_r"):]
        expert = name.endswith("_expert")
        n = int(name.removesuffix("_expert"))
        labels = "expert" if expert else "executed"
        return paths.set_fields(config, data__store=_stores("dt", n),
                                init_from=workdir(n - 1, labels), data__action_labels=labels)
    raise ValueError(f"unknown DT stage {arg!r}: nodrift, drift_k60, drift_rN[_expert], "
                     "drift_xN[_steer], drift_sN, drift_awN, drift_top25, "
                     "drift_hold[_hidden|N], drift_macro[N][_sS], full_macro[N][_sS], bc_macro[_sS], "
                     "<drift|full|bc>_<start|onset>[_sS], nodrift_xN, "
                     "nodrift_bc_xN")
