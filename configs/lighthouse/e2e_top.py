"""The fast laps' step, then DAgger on its own laps with the fast laps kept: rounds of the
end-to-end DriftModel that learn where the fast line sticks without losing it.

    python -m jaxkart.experiment configs/lighthouse/e2e_top.py

Session 20 (docs/closed_loop.md): round 1's DriftModel trained 500 more steps on the best
quarter of its data by return (e2e_rounds.py's drift_e2e_r1_top) laps 585.5-587.5 in three
seeds, the fastest DTs here, but two seeds of three lose a lap at 413-414 m, just after the
drifts the fast laps taught them. Its own round (e2e_rounds.py's t2m/t2x, the best quarter of
everything again) did not help: a rollout that sticks there has a low return, so the best
quarter drops exactly the laps that show the way back.

Here, for a training seed S:
- round 0, drift_top_c0[_sS]: the round-1 DriftModel (the committed
  results/lighthouse/model_e2e_r1[_sS] (COMMITTED_R1), so the lane runs from nothing in the
  collections and its own trainings; a seed without one trains e2e_rounds.py's
  drift_e2e_r1_expert_sS first, by the stages that come before its round 0) trained
  TOP_STEPS more on the best TOP_FRACTION by return of the macro coach's 300 laps;
- round N, drift_top_cN[_sS]: round N-1 drives 60 laps with the drift macro (dagger_collect.py:
  tcmN[_sS] noiseless, tcxN[_sS] with steering noise; the coach labels every step), and
  training continues TOP_STEPS from it on the coach's best quarter plus every rollout of rounds
  1..N (data.top_exempt: the rollouts are all kept, however slow), the coach's steer as the
  steer target wherever the DT drove (the recipe's data.action_labels=expert_steer), the rest
  as executed, with their true returns-to-go.
- beside round N <= AW_ROUNDS[S], drift_top_cN_aw[_sS]: the same start and rollouts, every coach
  lap kept, each step's loss weighted by its advantage over the next 80 m instead.
Then a screen on race seeds 9000+ (10 runs) of every round at TARGETS beside the two drift
coaches, and each round's row on the protocol (20 runs, seeds 1234+, the closed-loop lane's
evaluation directory) at PICKED.

Session 21 (docs/closed_loop.md): round 1 of seed 0, DriftModel_top_c1_s0, lapped the protocol
in a median of 584.5 (mean 585.1), 20/20 without a rescue (round 0: 587.5, 19/20); it ships as
results/lighthouse/model_top_c1. Session 22: seeds 1 and 2's round 1 lapped in 600 and 588,
both 20/20 without a rescue (round 0: 611 with 19/20, 599 with 16/20), and seed 1's round 2,
DriftModel_top_c2_s1, in 583 (mean 583.65, 20/20), shipped as results/lighthouse/model_top_c2_s1.
Session 23: round 3 in every seed (588, 587, 584) and beside it the advantage weights on top
(drift_top_c3_tw: 589, 588, 580; seed 2's, DriftModel_top_c3_tw_s2, 580 with mean 583.25 and
20/20, shipped as results/lighthouse/model_top_c3_tw_s2). Every row laps on one of two lines,
577-582 or 588-590, and its median is the line 10 of its 20 runs take: no round or variant is
at 583 in all three seeds.

After the DriftModel's seeds, the other families of e2e_rounds.py through the same rounds
(OTHER_ROUNDS): the FullModel (its acceleration learned too; rows FullModel_top_cN_sS, its
rollouts fcmN/fcxN) and the behaviour-cloning control (no returns; BC_top_cN_sS, bcmN/bcxN),
each from its own round-1 model of e2e_rounds.py's recipe (committed in OTHER_COMMITTED_R1, or
trained first by this file: e2e_macro_shipped's round 0, its rollouts, its round 1).
"""

from configs.lighthouse import dt, e2e_macro, e2e_macro_shipped, e2e_rounds, paths
from configs.lighthouse import stages as s

SEEDS = (0, 1, 2)
# Each seed's rounds, as they ran: seed 0's round 2 (session 21: 590, 20/20) was slower than its
# round 1 (584.5; 4/3/13, p = 0.049); seed 1's round 2 (session 22: 583, 20/20) was faster than
# its round 1 (600; 19/1/0, p = 3.8e-6); seed 2's round 2 (589, 20/20) tied its round 1 (588; 8/4/8).
# Session 23: a third round in every seed (588, 587, 584: seed 2's faster than its round 2,
# 9/7/4, p = 0.27; seed 0's 14/1/5, p = 0.064; seed 1's slower, 4/4/12, p = 0.077).
ROUNDS = {0: 3, 1: 3, 2: 3}
# Each seed's rounds that train the advantage-weighted variant beside: seed 0's round 1 in
# session 21 was neither faster nor steadier (587 with 19/20 against 584.5 with 20/20), so the
# other seeds and later rounds go on without it (13 minutes a round saved).
AW_ROUNDS = {0: 1, 1: 0, 2: 0}
# Each seed's rounds that also train the lane's round with the advantage weights on top
# (drift_top_cN_tw[_sS]: the same start, data, best quarter and every rollout kept, each step's
# loss weighted as train_aw's). Session 23: in every round the DT's laps split into two lines,
# 577-582 steps and 588-590, by whether it starts one more drift (each seed at its own place;
# seed 2's at about 155 m, after the first corner's); the weights count most the steps followed
# by the faster line. Against round 3 without them: seed 0 589 (6/3/11), seed 1 588 (7/2/11),
# seed 2 580 (8/7/5, p = 0.58).
TW_ROUNDS = {0: (3,), 1: (3,), 2: (3,)}
# Each seed's rounds that also train the lane's round with the best laps counted more
# (drift_top_cN_uw[_sS]: the same start and data, the best UPWEIGHT[0] of the training laps by
# return seen UPWEIGHT[1] times an epoch instead of the recipe's 3). Session 26: in seed 0's
# round 3 that best tenth is 24 of the coach's laps (538-573 steps) and 2 rollouts, not the
# DT's fast line; FW_ROUNDS ranks the rollouts alone.
UW_ROUNDS = {0: (3,), 1: (3,), 2: (3,)}
UPWEIGHT = (0.1, 10)
# Each seed's rounds that also train the lane's round with its own fast laps counted more
# (drift_top_cN_fw[_sS]: the best FAST_WEIGHT[0] of rounds 1..N's training rollouts by return,
# data.upweight_stores, seen FAST_WEIGHT[1] times an epoch; the coach's laps once). Session 26:
# the best tenth of seed 0's rounds 1-3 rollouts lapped in 572-582 steps, the fast line.
# Each variant's tag, fraction and times. Session 26, seed 0's round 3 on the protocol (runs of
# 583 steps or fewer / 20): fw 7 (median 588.5, mean 585.35), fw30 4 (589, 587.05), round 3
# without them retrained beside them 1 (588.5, 590.4), uw 4 (589, 586.45); fw against that
# round 3 11/5/4 (p = 0.12), fw30 8/3/9: no dose-response. Seed 1's fw: 591.5, mean 612.05,
# 6 of 20 runs rescued (its round 3 in session 23: 587, none): not a recipe.
FW_ROUNDS = {0: (3,), 1: (3,), 2: (3,)}
FAST_WEIGHTS = {"fw": (0.1, 10), "fw30": (0.1, 30)}
# Each seed's rounds that also train the lane's round with a finer return scale
# (drift_top_cN_rs[_sS]: the same start and data, model.rtg_scale RTG_SCALE instead of 100, the
# start's return embedding rescaled so it acts as before). Session 27: open loop on seed 0's
# round-3 rollouts (tcm_r3), round 2's drift logit at the fast drift's place moved by at most
# 0.05 for targets 20 below to 40 above the lap's own: the drift decision ignores the return.
# Laps that take the fast line return about 10 more than those that do not (0.1 at scale 100).
RS_ROUNDS = {0: (3,), 1: (3,), 2: (3,)}
RTG_SCALE = 10.0
# Each seed's rounds that also train the lane's round on rollouts whose near-even drift
# decisions were drawn (drift_top_cN_ss[_sS]: round N-1's model drives SAMPLE_LANE's 30 laps,
# dagger_collect.py:tcsN; the rs variant's data and scale, and those laps kept beside them).
# A deterministic DT's own laps show one action per state, so their returns cannot teach it
# which decision pays; drawn decisions show both, each with its return.
SAMPLE_LANES = {"drift": "tcs", "full": "fcs", "bc": "bcs", "fulla": "fas",
                "bca": "bas"}  # each family's drawn-decision lane
SAMPLE_LANE = SAMPLE_LANES["drift"]
SS_ROUNDS = {0: (3,), 1: (3,), 2: (3,)}
# Each seed's rounds that also train ss without the finer scale (drift_top_cN_ds[_sS]: the
# drawn laps at model.rtg_scale 100), to tell the two apart.
DS_ROUNDS = {0: (3,), 1: (), 2: ()}
# The round whose ss variant the final rows name, <DriftModel|FullModel|BC>_final_sS
# (session 27: the DriftModel's 580, 580 and 579, each 20/20).
FINAL_ROUND = 3
# The other families' rounds (by seed) that train the ss variant too, with OTHER_ROUNDS.
OTHER_SS_ROUNDS = {family: {0: (3,), 1: (3,), 2: (3,)}
                   for family in ("full", "bc", "fulla", "bca")}
TOP_FRACTION = e2e_rounds.TOP_FRACTION  # 0.25: 75 of the coach's 300 laps (train split: 60)
TOP_STEPS = e2e_rounds.TOP_STEPS  # 500
# The committed round-1 DriftModels (e2e_rounds.py's drift_e2e_r1_expert[_sS]) a seed's round 0
# starts from; a seed without one trains its own first (e2e_rounds.py's stages).
COMMITTED_R1 = {0: "results/lighthouse/model_e2e_r1",  # session 19: 589, 20/20
                1: "results/lighthouse/model_e2e_r1_s1",  # session 21's retraining: 591, 20/20
                2: "results/lighthouse/model_e2e_r1_s2"}  # session 22's retraining: 589, 20/20
TARGETS = (300, 340)
PICKED = 300  # session 20's pick for the fast laps' step (e2e_rounds.TOP_PICKED)
ADVANTAGE = (80.0, 2.0)  # metres ahead, and steps of temperature (configs/lighthouse/dt.py:drift_aw3)
# each family's rollouts, without and with steering noise (dagger_collect.py)
FAMILY_LANES = {"drift": ("tcm", "tcx"), "full": ("fcm", "fcx"), "bc": ("bcm", "bcx"),
                "fulla": ("fam", "fax"), "bca": ("bam", "bax")}
LANES = FAMILY_LANES["drift"]
# The other families' rounds by training seed, in the order they run (the DriftModel's: ROUNDS).
# The FullModel's seed 0 through round 3, and OTHER_SS_ROUNDS's drawn decisions there: the
# DriftModel's recipe of session 27.
# Session 28: its seeds 1 and 2 and the behaviour-cloning control's three seeds through the same
# lane (their round-1 models trained first by this file: none is committed).
OTHER_ROUNDS = {family: {0: 3, 1: 3, 2: 3} for family in ("full", "bc", "fulla", "bca")}
# Session 28: the FullModel's seed 0 through that lane lapped in 590 (FullModel_top_c3_ss_s0,
# 20/20): its MSE acceleration head, fit to the coach's throttle of 0 or 1, drives at 0.94-0.98
# of full on 18-40 % of its steps. "fulla" is the same FullModel lane with the acceleration a
# decision (model.acceleration_threshold: full where the head's output exceeds 1/2, the
# Bernoulli reading of that head, as the drift's logit > 0), in every round's rollouts and rows;
# "bca" the behaviour-cloning control's lane with it (BC is the FullModel's network).
ACCELERATION_THRESHOLD = 0.5
# A family that is another's network with flags added: (that family, the flags). It starts from
# that family's round-1 model and trains as it does.
_DECIDED = [f"--config.model.acceleration_threshold={ACCELERATION_THRESHOLD:g}"]
DERIVED = {"fulla": ("full", _DECIDED), "bca": ("bc", _DECIDED)}
# The rows' stems of a derived family (its final rows take MODEL's <Model>_final_sS); the family
# it derives from then names its final rows <Model>_top_cN_ss_sS.
ROW_STEM = {"fulla": "FullModel_acc", "bca": "BC_acc"}
# Their round-1 models in the repository, by seed. The FullModel's seed 0: session 23's retraining
# of e2e_rounds.py's full_e2e_r1_expert (row FullModel_e2e_r1_expert_s0_again: 601, 20/20).
OTHER_COMMITTED_R1 = {"full": {0: "results/lighthouse/model_full_e2e_r1"}, "bc": {}}
MODEL = {**e2e_macro_shipped.ROW, "fulla": "FullModel", "bca": "BC"}  # each family's rows' model
COACH_STORES = (paths.HOLD_MACRO, paths.HOLD_START)  # the macro coach's 300 laps


_suffix = e2e_rounds._suffix  # "_sS" for seeds S > 0, "" for seed 0


def workdir(n: int, seed: int = 0, family: str = "drift") -> str:
    """Round n's model of a training seed and family (round 0: the fast laps' step alone)."""
    return f"{paths.CLOSED}/{family}_top_c{n}{_suffix(seed)}"


def base_family(family: str) -> str:
    """The family whose round-1 model and training recipe a family takes (DERIVED)."""
    return DERIVED.get(family, (family, []))[0]


def start(seed: int, family: str = "drift") -> str:
    """Whom round 0 starts from: the lane's round-1 model of that seed and family (committed,
    or trained by the seed's own stages; a derived family's: its base family's)."""
    family = base_family(family)
    committed = COMMITTED_R1 if family == "drift" else OTHER_COMMITTED_R1.get(family, {})
    return committed.get(seed) or e2e_rounds.learner(1, seed, family)


def rollouts(n: int, seed: int = 0, family: str = "drift") -> list[str]:
    """The stores of rounds 1..n's rollouts of a training seed and family."""
    return [f"{paths.DAGGER_DATA}/{lane}_r{r}{_suffix(seed)}"
            for r in range(1, n + 1) for lane in FAMILY_LANES[family]]


def train(n: int, seed: int = 0, family: str = "drift") -> dict:
    # the lane's recipe, labels, seeds and the family's outputs
    base = e2e_rounds.train(1, seed, e2e_rounds.LANE, base_family(family))
    keep = [a for a in base["args"] if not a.startswith(
        ("--config.init_from=", "--config.data.store=", "--config.train.steps="))]
    keep += DERIVED.get(family, ("", []))[1]
    mine = rollouts(n, seed, family)
    extra = [f"--config.data.top_exempt={','.join(mine)}"] if mine else []
    r = workdir(n, seed, family)
    return dict(base, name=r.rsplit("/", 1)[-1], workdir=r,
                args=[*keep, f"--config.data.store={','.join([*COACH_STORES, *mine])}",
                      f"--config.init_from={workdir(n - 1, seed, family) if n else start(seed, family)}",
                      f"--config.data.top_fraction={TOP_FRACTION}", *extra,
                      f"--config.train.steps={TOP_STEPS}"])


def _reworked(base: dict, r: str, drop: tuple[str, ...] = (), add=()) -> dict:
    """Training stage `base` in workdir r, its flags starting with `drop` left out and `add`
    appended."""
    return dict(base, name=r.rsplit("/", 1)[-1], workdir=r,
                args=[*(a for a in base["args"] if not a.startswith(drop)), *add])


def _variant(n: int, seed: int, r: str, drop: tuple[str, ...] = (), add=(),
             family: str = "drift") -> dict:
    """Round n's training (`train`) of a family in workdir r, its flags starting with `drop`
    left out and `add` appended."""
    return _reworked(train(n, seed, family), r, drop, add)


def _advantage_flags() -> list[str]:
    horizon, beta = ADVANTAGE
    return [f"--config.data.advantage_horizon={horizon:g}", f"--config.data.advantage_beta={beta:g}"]


_UPWEIGHT_FLAGS = ("--config.data.upweight_fraction=", "--config.data.upweight=")


def _upweight_flags(fraction: float, times: int) -> list[str]:
    return [f"--config.data.upweight_fraction={fraction:g}", f"--config.data.upweight={times:d}"]


def train_aw(n: int, seed: int = 0) -> dict:
    """Round n with the best pieces of every lap weighted instead of the best laps kept: the
    same start and data, every coach lap and rollout, each step's loss weighted by how much
    sooner than the data's median at that place it covered the next ADVANTAGE[0] metres
    (data.advantage_horizon, session 9's segment-level self-imitation, temperature ADVANTAGE[1])."""
    return _variant(n, seed, aw_workdir(n, seed),
                    ("--config.data.top_fraction=", "--config.data.top_exempt="),
                    _advantage_flags())


def aw_workdir(n: int, seed: int = 0) -> str:
    return f"{paths.CLOSED}/drift_top_c{n}_aw{_suffix(seed)}"


def train_tw(n: int, seed: int = 0) -> dict:
    """Round n as `train` trains it (the coach's best quarter, every rollout kept), each step's
    loss weighted by its advantage over the next ADVANTAGE[0] metres on top."""
    return _variant(n, seed, tw_workdir(n, seed), add=_advantage_flags())


def tw_workdir(n: int, seed: int = 0) -> str:
    return f"{paths.CLOSED}/drift_top_c{n}_tw{_suffix(seed)}"


def train_uw(n: int, seed: int = 0) -> dict:
    """Round n as `train` trains it, the best UPWEIGHT[0] of its training laps by return seen
    UPWEIGHT[1] times an epoch."""
    return _variant(n, seed, uw_workdir(n, seed), _UPWEIGHT_FLAGS, _upweight_flags(*UPWEIGHT))


def uw_workdir(n: int, seed: int = 0) -> str:
    return f"{paths.CLOSED}/drift_top_c{n}_uw{_suffix(seed)}"


def train_fw(n: int, seed: int = 0, tag: str = "fw") -> dict:
    """Round n as `train` trains it, the best FAST_WEIGHTS[tag][0] of its own training rollouts
    (rounds 1..n) by return seen FAST_WEIGHTS[tag][1] times an epoch, every other lap once."""
    return _variant(n, seed, fw_workdir(n, seed, tag), _UPWEIGHT_FLAGS,
                    [*_upweight_flags(*FAST_WEIGHTS[tag]),
                     f"--config.data.upweight_stores={','.join(rollouts(n, seed))}"])


def fw_workdir(n: int, seed: int = 0, tag: str = "fw") -> str:
    return f"{paths.CLOSED}/drift_top_c{n}_{tag}{_suffix(seed)}"


def train_rs(n: int, seed: int = 0) -> dict:
    """Round n as `train` trains it, returns embedded at the finer scale RTG_SCALE."""
    return _variant(n, seed, rs_workdir(n, seed), add=[f"--config.model.rtg_scale={RTG_SCALE:g}"])


def rs_workdir(n: int, seed: int = 0) -> str:
    return f"{paths.CLOSED}/drift_top_c{n}_rs{_suffix(seed)}"


def sampled(n: int, seed: int = 0, family: str = "drift") -> str:
    """Round n's rollouts with drawn drift decisions (by the family's round n-1 model)."""
    return f"{paths.DAGGER_DATA}/{SAMPLE_LANES[family]}_r{n}{_suffix(seed)}"


def train_ss(n: int, seed: int = 0, family: str = "drift") -> dict:
    """train_rs's round n with round n's drawn-decision rollouts added (kept whatever their
    return, as every rollout is)."""
    mine = [*rollouts(n, seed, family), sampled(n, seed, family)]
    return _variant(n, seed, ss_workdir(n, seed, family),
                    ("--config.data.store=", "--config.data.top_exempt="),
                    [f"--config.data.store={','.join([*COACH_STORES, *mine])}",
                     f"--config.data.top_exempt={','.join(mine)}",
                     f"--config.model.rtg_scale={RTG_SCALE:g}"], family)


def train_ds(n: int, seed: int = 0) -> dict:
    """train_ss's round n at the recipe's return scale (no model.rtg_scale flag)."""
    return _reworked(train_ss(n, seed), ds_workdir(n, seed), ("--config.model.rtg_scale=",))


def ds_workdir(n: int, seed: int = 0) -> str:
    return f"{paths.CLOSED}/drift_top_c{n}_ds{_suffix(seed)}"


def ss_workdir(n: int, seed: int = 0, family: str = "drift") -> str:
    return f"{paths.CLOSED}/{family}_top_c{n}_ss{_suffix(seed)}"


# Session 32: each family's rounds (by seed) that also train the ss variant with the coach's
# drift decisions as labels (<family>_top_cN_dl[_sS]: data.action_labels=expert_steer_drift, the
# same start and data, no new collection). Session 31 found the FullModel's slow line to be one
# skipped drift at about 155 m that the coach's labels start at 160-180 m in 40-60 % of its
# round-3 laps; expert_steer keeps the learner's own drift decision, so DAgger never labels it.
DRIFT_LABEL_ROUNDS = {"fulla": {0: (3,), 1: (3,), 2: (3,)}}
DRIFT_LABELS = "expert_steer_drift"


def train_dl(n: int, seed: int = 0, family: str = "fulla") -> dict:
    """train_ss's round n with the coach's drift decisions as the drift labels too."""
    return _reworked(train_ss(n, seed, family), dl_workdir(n, seed, family),
                     ("--config.data.action_labels=",), [f"--config.data.action_labels={DRIFT_LABELS}"])


def dl_workdir(n: int, seed: int = 0, family: str = "fulla") -> str:
    return f"{paths.CLOSED}/{family}_top_c{n}_dl{_suffix(seed)}"


# Session 32: the seeds whose FullModel round 3 (fulla) also trains from the DriftModel's final
# model of that seed instead of its own round 2 (fulla_top_c3_dm[_sS]: train_ss's data and
# flags, init_from drift_top_c3_ss[_sS]). The two networks are the same, their action head
# always four wide: the DriftModel's acceleration output never had a loss and its acceleration
# input was always 1, so the throttle is learnt new, on the lane's data, from a model that takes
# the fast line on 13-15 of 20 laps where the FullModel's takes it on 6-8.
DRIFT_START_SEEDS = (0, 1, 2)


def train_dm(seed: int = 0) -> dict:
    """The FullModel's FINAL_ROUND (train_ss, family fulla) from DriftModel_final_sS's model."""
    return _reworked(train_ss(FINAL_ROUND, seed, "fulla"), dm_workdir(seed),
                     ("--config.init_from=",), [f"--config.init_from={ss_workdir(FINAL_ROUND, seed)}"])


def dm_workdir(seed: int = 0) -> str:
    return f"{paths.CLOSED}/fulla_top_c{FINAL_ROUND}_dm{_suffix(seed)}"


# Session 32: each family's seeds whose FINAL_ROUND also trains on a second batch of 30
# drawn-decision laps (MORE_SAMPLE_LANES's, by the same round-2 model, other race seeds):
# <family>_top_cN_s60[_sS], train_ss with 60 drawn laps instead of 30. The drawn laps that take
# the fast line return more, so they are among the laps data.upweight counts three times.
MORE_SAMPLE_LANES = {"fulla": "fat"}
MORE_DRAWN_SEEDS = {"fulla": (0, 1, 2)}


def more_sampled(n: int, seed: int = 0, family: str = "fulla") -> str:
    """Round n's second batch of drawn-decision rollouts."""
    return f"{paths.DAGGER_DATA}/{MORE_SAMPLE_LANES[family]}_r{n}{_suffix(seed)}"


def train_s60(seed: int = 0, family: str = "fulla") -> dict:
    """train_ss's FINAL_ROUND with the second batch of drawn laps beside the first."""
    n = FINAL_ROUND
    mine = [*rollouts(n, seed, family), sampled(n, seed, family), more_sampled(n, seed, family)]
    return _on_rollouts(train_ss(n, seed, family), s60_workdir(seed, family), mine)


def _on_rollouts(base: dict, r: str, mine: list[str]) -> dict:
    """Training stage `base` in workdir r on the coach's laps and the rollout stores `mine`,
    every one of them kept (data.top_exempt)."""
    return _reworked(base, r, ("--config.data.store=", "--config.data.top_exempt="),
                     [f"--config.data.store={','.join([*COACH_STORES, *mine])}",
                      f"--config.data.top_exempt={','.join(mine)}"])


def s60_workdir(seed: int = 0, family: str = "fulla") -> str:
    return f"{paths.CLOSED}/{family}_top_c{FINAL_ROUND}_s60{_suffix(seed)}"


def _more_drawn_lane() -> list[dict]:
    """MORE_DRAWN_SEEDS's collections and trainings, then one evaluation of their rows
    (<stem>_top_cN_s60_sS) beside the coaches."""
    out, rows = [], []
    for family, seeds in MORE_DRAWN_SEEDS.items():
        stem = ROW_STEM.get(family, MODEL[family])
        for seed in seeds:
            out += e2e_rounds._collections((MORE_SAMPLE_LANES[family],), FINAL_ROUND, seed)
            out.append(train_s60(seed, family))
            rows += row(FINAL_ROUND, seed, name=stem + "_top_c{n}_s60_s{seed}",
                        r=s60_workdir(seed, family))
    return out + [s.evaluation("eval_session32_drawn", ["coach_macro", *rows])] if out else []


def _session32_lane() -> list[dict]:
    """DRIFT_LABEL_ROUNDS's and DRIFT_START_SEEDS's trainings, then one evaluation of their rows
    (<stem>_top_cN_dl_sS, FullModel_acc_top_c3_dm_sS) beside the coaches."""
    trains, rows = [], []
    for family, by_seed in DRIFT_LABEL_ROUNDS.items():
        stem = ROW_STEM.get(family, MODEL[family])
        for seed, rounds in by_seed.items():
            for n in rounds:
                trains.append(train_dl(n, seed, family))
                rows += row(n, seed, name=stem + "_top_c{n}_dl_s{seed}",
                            r=dl_workdir(n, seed, family))
    for seed in DRIFT_START_SEEDS:
        trains.append(train_dm(seed))
        rows += row(FINAL_ROUND, seed, name=ROW_STEM["fulla"] + "_top_c{n}_dm_s{seed}",
                    r=dm_workdir(seed))
    return trains + [s.evaluation("eval_session32", ["coach_macro", *rows])] if trains else []


# Session 33: the seeds whose FullModel FINAL_ROUND also trains its throttle alone on the
# DriftModel's final model (fulla_top_c3_ho[_sS]: train_dm's start and train_ss's data, flags and
# labels, with train.only_outputs=acceleration: only the action head's acceleration column
# learns, every other weight stays the DriftModel's, and model.hidden_action_inputs=acceleration,
# so its network sees the throttle input at 1 as the DriftModel always did). Session 32's dm
# (the same start, every weight trained) lost the DriftModel's fast line in 500 steps, and
# session 30's threshold screen found the throttle's lifts (4-7 % of the FullModel's steps) cost
# no time: what the FullModel lacks is the DriftModel's line, not a better throttle.
HEAD_ONLY_SEEDS = (0, 1, 2)
_HEAD_ONLY = ("--config.train.only_outputs=('acceleration',)",
              "--config.model.hidden_action_inputs=('acceleration',)")


def train_ho(seed: int = 0) -> dict:
    """train_dm with the throttle's output alone trained (_HEAD_ONLY)."""
    return _reworked(train_dm(seed), ho_workdir(seed), add=_HEAD_ONLY)


def ho_workdir(seed: int = 0) -> str:
    return f"{paths.CLOSED}/fulla_top_c{FINAL_ROUND}_ho{_suffix(seed)}"


# Session 33: ho's throttle column, a linear read-out of features that never learnt the throttle,
# fit the coach's 0/1 throttle no better than a constant at the recipe's learning rate (validation
# MSE 0.126 against the end-to-end FullModel's 0.031). hl: the same at a read-out's learning
# rate and twice the steps (HEAD_LR).
HEAD_LR = (3e-3, 1000)


def train_hl(seed: int = 0) -> dict:
    """train_ho at HEAD_LR's learning rate and steps."""
    lr, steps = HEAD_LR
    return _reworked(train_ho(seed), hl_workdir(seed),
                     ("--config.optim.learning_rate=", "--config.train.steps="),
                     [f"--config.optim.learning_rate={lr:g}", f"--config.train.steps={steps}"])


def hl_workdir(seed: int = 0) -> str:
    return f"{paths.CLOSED}/fulla_top_c{FINAL_ROUND}_hl{_suffix(seed)}"


# Session 33: the seeds whose FullModel FINAL_ROUND also trains on laps of the DriftModel's final
# model beside its own data (fulla_top_c3_dd[_sS]: train_dm, the same start DriftModel_final_sS
# and train_ss's data, with 30 laps DriftModel_final_sS drives, FINAL_DRIVER_LANES, and 30 with
# steering noise added, every one kept; the recipe's labels: the coach's steer, the driver's
# own drift and throttle, full on the DriftModel's laps). Session 32's dm trained from that
# model on the FullModel's laps alone, which take the fast line on 6-8 of 20 runs against its
# 13-15, and lost it; here the data show that line as often as the DriftModel takes it.
FINAL_DRIVER_LANES = {"dfm": 3_200_000, "dfx": 3_300_000}  # lane: race seed base (dagger_collect)
FINAL_DRIVER_SEEDS = (0, 1, 2)


def final_driver(n: int, seed: int = 0) -> str:
    """Who drives FINAL_DRIVER_LANES's round n (= FINAL_ROUND + 1): DriftModel_final_sS."""
    if n != FINAL_ROUND:
        raise ValueError(f"the final model's laps are round {FINAL_ROUND + 1} only, not {n + 1}")
    return ss_workdir(FINAL_ROUND, seed)


def final_driven(seed: int = 0) -> list[str]:
    """The stores of the DriftModel's final model's laps of a seed."""
    return [f"{paths.DAGGER_DATA}/{lane}_r{FINAL_ROUND + 1}{_suffix(seed)}"
            for lane in FINAL_DRIVER_LANES]


def train_dd(seed: int = 0) -> dict:
    """train_dm with the DriftModel's final model's laps (final_driven) beside its data."""
    n = FINAL_ROUND
    mine = [*rollouts(n, seed, "fulla"), sampled(n, seed, "fulla"), *final_driven(seed)]
    return _on_rollouts(train_dm(seed), dd_workdir(seed), mine)


def dd_workdir(seed: int = 0) -> str:
    return f"{paths.CLOSED}/fulla_top_c{FINAL_ROUND}_dd{_suffix(seed)}"


def _final_driver_lane() -> list[dict]:
    """FINAL_DRIVER_SEEDS's collections and dd trainings, then one evaluation of their rows
    (FullModel_acc_top_c3_dd_sS) beside the coaches."""
    out, rows = [], []
    for seed in FINAL_DRIVER_SEEDS:
        out += e2e_rounds._collections(tuple(FINAL_DRIVER_LANES), FINAL_ROUND + 1, seed)
        out.append(train_dd(seed))
        rows += row(FINAL_ROUND, seed, name=ROW_STEM["fulla"] + "_top_c{n}_dd_s{seed}",
                    r=dd_workdir(seed))
    return out + [s.evaluation("eval_session33_dd", ["coach_macro", *rows])] if out else []


# Session 33: hl's throttle threshold, picked on race seeds 9000+ (0.5, 0.3 and 0.15 on its three
# seeds: 0.3 faster than 0.5 on 16 runs of 30, slower on 5; 0.15 rescued 6 times) and played on
# the protocol beside hl at 0.5: 581.5, 581 and 580, each 20/20 (on seeds 7000+ 581.5, 580, 580).
HL_THRESHOLD = 0.3
# The families whose issue rows, <Model>_final_sS, are a later variant's rather than their
# FINAL_ROUND ss rows (which keep the lane's name, <stem>_top_cN_ss_sS): (its workdir, the rows'
# added options). Session 33: the FullModel's are hl's at HL_THRESHOLD, its throttle learnt
# alone on the DriftModel's final weights; the end-to-end recipe's rows were FullModel_final_sS
# until then (584, 586, 590.5), FullModel_acc_top_c3_ss_sS since.
FINAL_ROWS = {"fulla": (hl_workdir, f"#acceleration_threshold={HL_THRESHOLD:g}")}


def _session33_lane() -> list[dict]:
    """HEAD_ONLY_SEEDS's trainings (ho, then hl), each followed by one evaluation of its rows
    (FullModel_acc_top_c3_<ho|hl>_sS) beside the coaches; hl's with FINAL_ROWS's FullModel rows
    (FullModel_final_sS, hl at HL_THRESHOLD) beside them."""
    out = []
    for tag, make, where in (("ho", train_ho, ho_workdir), ("hl", train_hl, hl_workdir)):
        trains = [make(seed) for seed in HEAD_ONLY_SEEDS]
        rows = [r for seed in HEAD_ONLY_SEEDS for r in row(
            FINAL_ROUND, seed, name=ROW_STEM["fulla"] + f"_top_c{{n}}_{tag}_s{{seed}}",
            r=where(seed))]
        if tag == "hl":
            rows += final_rows("fulla")
        out += trains + [s.evaluation("eval_session33" + ("" if tag == "ho" else "_" + tag),
                                      ["coach_macro", *rows])] if trains else []
    return out


def final_rows(family: str) -> list[str]:
    """A FINAL_ROWS family's issue rows, <Model>_final_sS, one a seed."""
    where, options = FINAL_ROWS[family]
    return [r + options for seed in HEAD_ONLY_SEEDS
            for r in row(FINAL_ROUND, seed, name=MODEL[family] + "_final_s{seed}", r=where(seed))]


def row(n: int, seed: int = 0, targets=(PICKED,), name: str = "DriftModel_top_c{n}_s{seed}",
        r: str | None = None):
    """Round n's controllers at `targets`, with the drift macro; r: the model's workdir
    (default: the DriftModel's round n, workdir(n, seed))."""
    hold, cooldown = dt.MACRO
    r = r or workdir(n, seed)
    return [f"{name.format(n=n, seed=seed, t=t)}=dt:{r}#target={t}"
            f"#hold={hold}#cooldown={cooldown}" for t in targets]


def final_family(family: str) -> bool:
    """Whether a family's FINAL_ROUND ss rows carry the issue's final names: not a family that
    another derives from (the derived one's are the recipe's)."""
    return not any(base == family for base, _ in DERIVED.values())


def ss_name(n: int, name: str, family: str = "drift") -> str:
    """The ss variant's row name: FINAL_ROUND's is the issue's <Model>_final_s{seed}, unless a
    later variant's rows carry it (FINAL_ROWS)."""
    return (MODEL[family] + "_final_s{seed}"
            if n == FINAL_ROUND and final_family(family) and family not in FINAL_ROWS
            else name.replace("}_", "}_ss_", 1))


def _rows(seed: int, targets, name: str, final: bool = False) -> list[str]:
    """Every round's controllers of a seed: round 0, then each round's variants (final: the ss
    variant of FINAL_ROUND under the issue's final name)."""
    out = row(0, seed, targets[:1], name)
    for n in range(1, ROUNDS[seed] + 1):
        out += row(n, seed, targets, name)
        if n <= AW_ROUNDS[seed]:
            out += row(n, seed, targets, name.replace("}_", "}_aw_", 1), aw_workdir(n, seed))
        if n in TW_ROUNDS[seed]:
            out += row(n, seed, targets, name.replace("}_", "}_tw_", 1), tw_workdir(n, seed))
        if n in UW_ROUNDS[seed]:
            out += row(n, seed, targets, name.replace("}_", "}_uw_", 1), uw_workdir(n, seed))
        for tag in FAST_WEIGHTS if n in FW_ROUNDS[seed] else ():
            out += row(n, seed, targets, name.replace("}_", f"}}_{tag}_", 1),
                       fw_workdir(n, seed, tag))
        if n in RS_ROUNDS[seed]:
            out += row(n, seed, targets, name.replace("}_", "}_rs_", 1), rs_workdir(n, seed))
        if n in SS_ROUNDS[seed]:
            out += row(n, seed, targets, ss_name(n, name) if final
                       else name.replace("}_", "}_ss_", 1), ss_workdir(n, seed))
        if n in DS_ROUNDS[seed]:
            out += row(n, seed, targets, name.replace("}_", "}_ds_", 1), ds_workdir(n, seed))
    return out


def _round1_lane(seed: int, family: str = "drift") -> list[dict]:
    """e2e_rounds.py's stages that make seed S's round-1 model of a family (round 0 and its
    rollouts)."""
    return [e2e_macro.train(seed, e2e_macro_shipped.workdir_base(family), e2e_macro_shipped.INIT,
                            family),
            *e2e_rounds._collections(e2e_rounds.FAMILIES[family][0], 1, seed),
            e2e_rounds.train(1, seed, e2e_rounds.LANE, family)]


def _other_lane(family: str, seed: int, rounds: int) -> list[dict]:
    """A family's rounds 0..rounds of one training seed, its round-1 model first where none is
    committed, then its protocol rows (no screen: the DriftModel's picked the target)."""
    base = base_family(family)
    made = seed in OTHER_COMMITTED_R1.get(base, {}) or (  # committed, or the base family's lane
        base != family and seed in OTHER_ROUNDS.get(base, {}))
    out = [] if made else _round1_lane(seed, base)
    out.append(train(0, seed, family))
    drawn = OTHER_SS_ROUNDS.get(family, {}).get(seed, ())
    for n in range(1, rounds + 1):
        out += e2e_rounds._collections(FAMILY_LANES[family], n, seed)
        out.append(train(n, seed, family))
        if n in drawn:
            out += e2e_rounds._collections((SAMPLE_LANES[family],), n, seed)
            out.append(train_ss(n, seed, family))
    name = ROW_STEM.get(family, MODEL[family]) + "_top_c{n}_s{seed}"
    rows = []
    for n in range(rounds + 1):
        rows += row(n, seed, name=name, r=workdir(n, seed, family))
        if n in drawn:
            rows += row(n, seed, name=ss_name(n, name, family), r=ss_workdir(n, seed, family))
    return out + [s.evaluation(f"eval_{family}_top_c{_suffix(seed)}", ["coach_macro", *rows])]


def stages():
    out = e2e_macro.collections()
    for seed in SEEDS:
        if seed not in COMMITTED_R1:
            out += _round1_lane(seed)
        out.append(train(0, seed))
        for n in range(1, ROUNDS[seed] + 1):
            out += e2e_rounds._collections(LANES, n, seed)
            out += [train(n, seed)] + ([train_aw(n, seed)] if n <= AW_ROUNDS[seed] else [])
            out += [train_tw(n, seed)] if n in TW_ROUNDS[seed] else []
            out += [train_uw(n, seed)] if n in UW_ROUNDS[seed] else []
            out += [train_fw(n, seed, tag) for tag in FAST_WEIGHTS] if n in FW_ROUNDS[seed] else []
            out += [train_rs(n, seed)] if n in RS_ROUNDS[seed] else []
            if n in SS_ROUNDS[seed]:
                out += e2e_rounds._collections((SAMPLE_LANE,), n, seed) + [train_ss(n, seed)]
            out += [train_ds(n, seed)] if n in DS_ROUNDS[seed] else []
        if seed == 0:  # round 0 at the pick only (session 20's screen: 340 lapped 9/10)
            out.append(e2e_rounds._screen("screen_top_c", _rows(0, TARGETS, "DriftModel_top_c{n}_t{t}"),
                                          "runs/screen/top_c"))
        out.append(s.evaluation(f"eval_top_c{_suffix(seed)}",
                                ["coach_macro", *_rows(seed, (PICKED,), "DriftModel_top_c{n}_s{seed}",
                                                       final=True)]))
    for family, rounds in OTHER_ROUNDS.items():
        for seed, n in rounds.items():
            out += _other_lane(family, seed, n)
    return (out + _session32_lane() + _more_drawn_lane() + _session33_lane()
            + _final_driver_lane())
