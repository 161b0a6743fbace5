"""``python -m sfs_jax.predict``: see :mod:`sfs_jax.deploy.predict`."""

import sys

from sfs_jax.deploy.predict import main

if __name__ == "__main__":
    sys.exit(main())
