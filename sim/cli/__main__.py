"""`python -m holocart.sim.cli`: the same as the `holocart` console script."""

import sys

from holocart.sim.cli.main import main

sys.exit(main())
