"""One lane of closed_loop.py: the DriftModel, then the FullModel, with the drift macro
(stages.macro_lane), for each training seed in turn: both drift-hold data sets, the model, its
evaluation, then its Online-DT rounds.

    python -m jaxkart.experiment configs/lighthouse/drift_macro.py
    python -m jaxkart.experiment configs/lighthouse/drift_macro.py drift_macro eval_dtm_r0
"""

from configs.lighthouse import stages as s


def stages():
    out = []
    for family in ("drift", "full"):
        for seed in s.MACRO_SEEDS:
            out += [stage for stage in s.macro_lane(seed, family=family)
                    if stage["name"] not in {x["name"] for x in out}]
        if family == "drift":
            out += s.macro_fixed_stages()
    return out
