"""Where the lighthouse stages read and write (relative to the repository root)."""

PAPER = "data/lighthouse_paper"  # configs/collect_paper.py: 150 coach episodes, drift on/off
NODRIFT = "data/lighthouse_nodrift"  # configs/collect_nodrift.py: 150 no-drift episodes
HOLD = "data/lighthouse_hold"  # configs/collect_drift_hold.py: 150 drift-hold episodes
HOLD_FOCUS = "data/lighthouse_hold_focus"  # configs/collect_hold_focus.py: holds of 10-24 steps
HOLD_MACRO = "data/lighthouse_hold_macro"  # configs/collect_hold_macro.py: the macro (16, 6)
HOLD_START = "data/lighthouse_hold_macro_start"  # configs/collect_hold_macro_start.py: the macro, perturbed starts
RUNS = "runs/paper"  # the base models (the same workdirs as configs/lighthouse/paper.py)
CLOSED = "runs/closed_loop"  # the closed-loop rounds' models and their evaluation
DAGGER_DATA = "data/closed_loop"  # the closed-loop rounds' episodes, one store per round


def set_fields(config, **fields):
    """config.a.b = v for every a__b=v (dotted paths written with __)."""
    for dotted, value in fields.items():
        *parents, name = dotted.split("__")
        node = config
        for parent in parents:
            node = node[parent]
        node[name] = value
    return config
