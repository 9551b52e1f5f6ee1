"""The evaluation's library, one module per concern; `jaxkart/evaluate.py` ties them together.

    protocol   controller specs ("name=dt:<workdir>#target=285"), the protocol, the perturbation
    checks     what is checked before anything runs: the track, DT and planner checkpoints
    episodes   the output directory's run records and the run loop (worker processes, videos)
    report     statistics, the paired sign test, Markdown tables, plots, runs.csv, summary.json
"""
