"""One lane of closed_loop.py: the final recipe (stages.final_lane), the drift-macro lane's
round 0 for the DriftModel, the FullModel and the FullModel's behaviour-cloning control (rows
DriftModel_final_sS, FullModel_final_sS, BC_final_sS, S = 0, 1, 2), each evaluated as it is
done; then the two other macro recipes measured against it (stages.recipe_lane).

    python -m jaxkart.experiment configs/lighthouse/final.py               # all, resumable
    python -m jaxkart.experiment configs/lighthouse/final.py bc_macro eval_bc_final_s0
"""

from configs.lighthouse import stages as s


def new_stages(before=()):
    """The lane's stages that are not in `before` (one list of stages: each name once)."""
    names, out = {x["name"] for x in before}, []
    for stage in s.final_lane() + s.recipe_lane():
        if stage["name"] not in names:
            names.add(stage["name"])
            out.append(stage)
    return out


def stages():
    return new_stages()
