"""The lighthouse experiments as config files, one per stage (see jaxkart/experiment.py)."""
