"""Throughput benchmarks: `python -m jaxkart.bench` (jaxkart/bench/suite.py says how it runs).

One module per part, each timed in its own process: train (jaxkart's train step), torch_reference
(the PyTorch reference of that step), flops, policy_latency, game (also
`python -m jaxkart.bench.game`); settings (the sizes of a run, every one a flag), report (the
completeness check and the tables).
"""

from jaxkart.bench.settings import PAPER, SHORT, Settings, model_config

__all__ = ["PAPER", "SHORT", "Settings", "model_config"]
