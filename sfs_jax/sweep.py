"""``python -m sfs_jax.sweep``: see :mod:`sfs_jax.studies.sweep_cli`."""

import sys

from sfs_jax.studies.sweep_cli import main

if __name__ == "__main__":
    sys.exit(main())
