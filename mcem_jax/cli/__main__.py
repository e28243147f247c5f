"""``python -m mcem_jax.cli``: the command line."""

import sys

from mcem_jax.cli import main

sys.exit(main())
