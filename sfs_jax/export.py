"""``python -m sfs_jax.export``: see :mod:`sfs_jax.deploy.export`."""

import sys

from sfs_jax.deploy.export import main

if __name__ == "__main__":
    sys.exit(main())
