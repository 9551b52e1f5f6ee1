"""The DriftModel's final recipe (e2e_rounds.py's round 1, then e2e_top.py's rounds) for the
NoDriftModel: steer its only output (acceleration 1, never a drift or a brake), on the no-drift
coach's laps, the no-drift coach labelling every step of its rollouts.

    python -m jaxkart.experiment configs/lighthouse/nodrift_top.py

Session 12's NoDriftModel (nodrift_explore.py: K=20 on the paper's frozen encoder) finished
20/20 at its round 3 in a median of 612.5, against the no-drift coach's 609: the issue's goal
(20/20 and below that coach) half met. The DriftModel's gains since came from the encoder
trained end to end with K=60 (e2e_macro_shipped.py), DAgger's labels on its own laps
(e2e_rounds.py) and the rounds on the coach's best quarter with every rollout kept
(e2e_top.py). Here the same, for a training seed S:
- round 0, nodrift_e2e_shipped[_sS]: the shipped DT (results/lighthouse/model) trained
  ROUND0_STEPS on collect_nodrift's 150 laps, its encoder end to end, the best tenth by return
  three times (e2e_macro.py's recipe, volume.END_TO_END);
- round 1, nodrift_e2e_r1_expert[_sS]: round 0 drives 30 laps alone at TARGETS (n2m1[_sS]) and
  30 with correlated steering noise (n2x1[_sS]), and trains ROUND_STEPS more on the coach's laps
  and those, the coach's steer the target wherever the DT drove;
- top round 0, nodrift_top_c0[_sS]: round 1 trained TOP_STEPS more on the coach's best
  TOP_FRACTION by return;
- top round N, nodrift_top_cN[_sS]: round N-1 drives ncmN[_sS] / ncxN[_sS] the same way, and
  training continues TOP_STEPS on the coach's best quarter plus every rollout of rounds 1..N,
  however slow (data.top_exempt).
Then each seed's rows on the protocol (the closed-loop lane's evaluation, beside the coaches and
the AI): NoDriftModel_e2e_shipped_sS, NoDriftModel_e2e_r1_expert_sS, NoDriftModel_top_cN_sS,
round ROUNDS as NoDriftModel_final_sS, all at PICKED. With no drift there is no decision to
draw, so e2e_top.py's drawn-decision (ss) round has no counterpart here.

Session 29 (docs/closed_loop.md), seed 0 on the protocol: round 0 607 (20/20, faster than the
no-drift coach's 609 on 14 runs, tied on 6), round 1 609 (the coach's steer as every target
makes it the coach again: slower than round 0 on 17 of 20 runs), top round 0 608 (20/20, 14/5/1).
"""

from configs.lighthouse import dagger_collect, e2e_macro, e2e_rounds, e2e_top, paths
from configs.lighthouse import stages as s
from configs.tracks import multitrack, volume

SEEDS = (0, 1, 2)
ROUNDS = 3  # top rounds after round 0, as the DriftModel's final recipe
ROUND0_STEPS = e2e_macro.STEPS  # 1000
ROUND_STEPS = e2e_rounds.ROUND_STEPS  # 500
TOP_STEPS = e2e_top.TOP_STEPS  # 500
TOP_FRACTION = e2e_top.TOP_FRACTION  # 0.25: 30 of the coach's 120 training laps
STORE = paths.NODRIFT  # collect_nodrift's 150 laps (30 noiseless, 60 + 60 with aim noise)
INIT = multitrack.SHIPPED
# The no-drift coach's laps return about 270 (its protocol row: median 270.86); the earlier
# NoDriftModels played at stages.DT_TARGET, and their rollouts' targets were the exploring
# lane's, around and above it.
TARGETS = dagger_collect.EXPLORE_TARGETS  # (285, 300, 315)
PICKED = s.DT_TARGET  # 285
FAMILY_ARGS = ["--config.model.predict=('steer',)"]  # configs/drift.py fixes the rest
# Rollout lanes: round 1's (by round 0), and the top rounds' (by top round N-1), each without
# and with steering noise (dagger_collect.py).
ROUND1_LANES = ("n2m", "n2x")
TOP_LANES = ("ncm", "ncx")
ROW = "NoDriftModel"

_suffix = e2e_rounds._suffix  # "_sS" for seeds S > 0, "" for seed 0


def e2e_workdir(n: int, seed: int = 0) -> str:
    """Round 0's (n = 0) or round 1's (n = 1, DAgger's labels) model of a training seed."""
    tail = "e2e_shipped" if n == 0 else f"e2e_r{n}_expert"
    return f"{paths.CLOSED}/nodrift_{tail}{_suffix(seed)}"


def workdir(n: int, seed: int = 0) -> str:
    """Top round n's model of a training seed."""
    return f"{paths.CLOSED}/nodrift_top_c{n}{_suffix(seed)}"


def rollouts(lanes, rounds, seed: int = 0) -> list[str]:
    return [f"{paths.DAGGER_DATA}/{lane}_r{r}{_suffix(seed)}" for r in rounds for lane in lanes]


def _train(r: str, seed: int, steps: int, store: list[str], init_from: str, *extra: str) -> dict:
    return volume.train(
        r.rsplit("/", 1)[-1], *volume.END_TO_END, *e2e_macro.recipe_args(seed, steps),
        *FAMILY_ARGS, *extra, workdir=r, store=",".join(store), init_from=init_from)


def train_e2e(n: int, seed: int = 0) -> dict:
    if n == 0:
        return _train(e2e_workdir(0, seed), seed, ROUND0_STEPS, [STORE], INIT)
    return _train(e2e_workdir(1, seed), seed, ROUND_STEPS,
                  [STORE, *rollouts(ROUND1_LANES, (1,), seed)], e2e_workdir(0, seed))


def train(n: int, seed: int = 0) -> dict:
    """Top round n: from top round n-1 (round 0: from round 1), the coach's best quarter and
    every rollout of top rounds 1..n."""
    mine = rollouts(TOP_LANES, range(1, n + 1), seed)
    exempt = [f"--config.data.top_exempt={','.join(mine)}"] if mine else []
    return _train(workdir(n, seed), seed, TOP_STEPS, [STORE, *mine],
                  workdir(n - 1, seed) if n else e2e_workdir(1, seed),
                  f"--config.data.top_fraction={TOP_FRACTION}", *exempt)


def row(name: str, r: str) -> str:
    return f"{name}=dt:{r}#target={PICKED:g}"


def rows(seed: int) -> list[str]:
    out = [row(f"{ROW}_e2e_shipped_s{seed}", e2e_workdir(0, seed)),
           row(f"{ROW}_e2e_r1_expert_s{seed}", e2e_workdir(1, seed))]
    for n in range(ROUNDS + 1):
        name = f"{ROW}_final_s{seed}" if n == ROUNDS else f"{ROW}_top_c{n}_s{seed}"
        out.append(row(name, workdir(n, seed)))
    return out


def lane(seed: int) -> list[dict]:
    """One training seed's stages, from the coach's data to its protocol rows."""
    out = [train_e2e(0, seed), *e2e_rounds._collections(ROUND1_LANES, 1, seed), train_e2e(1, seed),
           train(0, seed)]
    for n in range(1, ROUNDS + 1):
        out += [*e2e_rounds._collections(TOP_LANES, n, seed), train(n, seed)]
    return out + [s.evaluation(f"eval_nodrift_top{_suffix(seed)}", rows(seed))]


def stages():
    # collect_nodrift (stages.base()), then each seed's lane
    return [s.base()[1]] + [stage for seed in SEEDS for stage in lane(seed)]
