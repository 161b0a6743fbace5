"""``python -m sfs_jax.aggregate``: see :mod:`sfs_jax.studies.aggregate`."""

import sys

from sfs_jax.studies.aggregate import main

if __name__ == "__main__":
    sys.exit(main())
