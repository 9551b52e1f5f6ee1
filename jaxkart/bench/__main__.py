"""python -m jaxkart.bench: see jaxkart/bench/suite.py."""

import sys

from jaxkart.bench.suite import main

sys.exit(main())
