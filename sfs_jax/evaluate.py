"""``python -m sfs_jax.evaluate``: see :mod:`sfs_jax.training.evaluate`."""

import sys

from sfs_jax.training.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
