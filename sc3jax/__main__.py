"""`python -m sc3jax`: the `sc3jax` command line."""

import sys

from sc3jax.cli import main

sys.exit(main())
