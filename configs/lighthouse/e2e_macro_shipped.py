"""e2e_macro.py's recipe from the shipped lighthouse DT instead of the multi-track one: the
macro's 300 coach laps, the best tenth three times, the encoder trained end to end, 1,000 steps,
three training seeds, each on the protocol.

    python -m jaxkart.experiment configs/lighthouse/e2e_macro_shipped.py

e2e_macro.py starts from configs/tracks/end_to_end.py's dt2, whose encoder learned to steer on
three tracks' frames first: hours of collection and training before lighthouse's own stage.
Here the start is the committed shipped DT (results/lighthouse/model, its encoder the paper's
frozen autoencoder), so the command runs from nothing in about the time of its collections and
its three trainings; and the pair of files answers whether the multi-track pretraining is what
made DriftModel_e2e_macro_s0 (596) fast. Then the FullModel (its acceleration learned too)
and its behaviour-cloning control (no returns), trained the same way, seed by seed.
"""

from configs.lighthouse import e2e_macro, paths
from configs.lighthouse import stages as s
from configs.tracks import multitrack

INIT = multitrack.SHIPPED
SEEDS = e2e_macro.SEEDS
# The target each family's row plays at, by its seed-0 screen (below). The DriftModel's
# (session 18): target 300 lapped 10/10 in a median of 589 (mean 589.6), target 360 9/10 in
# 601. The FullModel's screen picks its own; the behaviour-cloning control ignores its target.
PICKED = {"drift": 300, "full": 300, "bc": 300}
ROW = {"drift": "DriftModel", "full": "FullModel", "bc": "BC"}


def workdir_base(family: str) -> str:
    return f"{paths.CLOSED}/{family}_e2e_shipped"


def row(seed: int, family: str = "drift") -> str:
    return e2e_macro.row(seed, ROW[family] + "_e2e_shipped_s{seed}", workdir_base(family),
                         PICKED[family])


def _family(family: str, seeds) -> list[dict]:
    """A family's trainings, seed by seed, each on the protocol once trained (seed 0's screen
    first: the DriftModel's and the FullModel's, at e2e_macro.TARGETS)."""
    r, out = workdir_base(family), []
    for seed in seeds:
        out.append(e2e_macro.train(seed, r, INIT, family))
        if seed == 0 and family != "bc":
            out.append(e2e_macro.screen(f"screen_{family}_e2e_shipped", r,
                                        f"runs/screen/{family}_e2e_shipped",
                                        ROW[family] + "_e2e_shipped_t{t}"))
        out.append(s.evaluation(f"eval_{family}_e2e_shipped_s{seed}",
                                ["coach_macro", row(seed, family)]))
    return out


def stages():
    # the DriftModel's three seeds first (session 18), then the FullModel and its
    # behaviour-cloning control, seed by seed
    out = e2e_macro.collections() + _family("drift", SEEDS)
    for seed in SEEDS:
        out += _family("full", [seed]) + _family("bc", [seed])
    return out
