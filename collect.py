"""Collects episodes into an episode store, resumably. See jaxkart/collect.py.

    python collect.py --config configs/collect_small.py [--config.workers=2 ...]
    python collect.py --config configs/collect_paper.py --shard 0/2   # machine 1 of 2, and
    python collect.py --config configs/collect_paper.py --shard 1/2   # machine 2: one store
    python collect.py --validate data/lighthouse_small
    python collect.py --repair_rewards data/lighthouse_paper   # stores collected before the cap
"""

import sys

from absl import app, flags
from ml_collections import config_flags

from jaxkart import cli
from jaxkart import collect as collect_lib
from jaxkart.game import GameSetupError

try:  # without --config, the default file and its overrides are read here
    _CONFIG = config_flags.DEFINE_config_file(
        "config", "configs/collect_small.py", "Collection config file (get_config()).")
except cli.BAD_FLAG as e:
    sys.exit(cli.flag_error(e, ""))
_VALIDATE = flags.DEFINE_string("validate", None, "Validate this store and exit.")
_SHARD = flags.DEFINE_string(
    "shard", "0/1", "i/n: collect only the episodes with index % n == i, so n machines sharing "
    "the store's filesystem fill it together (each resumable alone).")
_REPAIR = flags.DEFINE_string(
    "repair_rewards", None, "Cap the progress in this store's rewards at laps x track length "
    "(episodes collected before that fix) and exit.")


def main(argv):
    if len(argv) > 1:
        sys.exit(f"error: unexpected arguments {argv[1:]}; see --help")
    if _VALIDATE.value:
        sys.exit(collect_lib.print_validation(_VALIDATE.value))
    if _REPAIR.value:
        sys.exit(collect_lib.repair_rewards(_REPAIR.value))
    try:
        config = _CONFIG.value
        config.store  # noqa: B018 - a config file that failed to load raises only when read
    except Exception as e:  # noqa: BLE001 - any failure of the user's config file
        sys.exit(f"error: cannot load --config: {cli.last_line(str(e))}")
    try:
        collect_lib.collect(config, collect_lib.parse_shard(_SHARD.value))
    except (ValueError, GameSetupError) as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    app.run(main, flags_parser=cli.flags_parser(""))
