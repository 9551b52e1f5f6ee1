"""Training configs: each file's `get_config(arg)` returns an ml_collections.ConfigDict.

Select one with `train.py --config configs/<name>.py[:runlocal]`; override any field with
`--config.<field>=<value>`.
"""
