"""``python -m sfs_jax.train``: see :mod:`sfs_jax.training.train`."""

import sys

from sfs_jax.training.train import main

if __name__ == "__main__":
    sys.exit(main())
