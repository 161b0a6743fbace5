"""``python -m sfs_jax.benchmark``: see :mod:`sfs_jax.benchmarks.model`."""

import sys

from sfs_jax.benchmarks.model import main

if __name__ == "__main__":
    sys.exit(main())
