"""The sweep command with a fake trainer, standing in for ``python -m sfs_jax.sweep`` in the
emitted Slurm scripts: ``python tests/_slurm_worker.py SWEEP_FILE --workdir DIR …``.

The fake run writes config.json and an eval.json whose mIoU depends only on the config. With
``FAKE_STOP_ONCE=1`` and a time limit, a run's first attempt stops early instead (a checkpoint
folder, no eval.json), as a training does at its ``train.max_minutes``.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from sfs_jax import config as config_lib
from sfs_jax.studies import sweep_cli


def fake_run(config, workdir) -> None:
    workdir = Path(workdir)
    (workdir / "config.json").write_text(config_lib.to_json(config))
    attempts = workdir / "attempts"
    attempts.write_text(attempts.read_text() + "x" if attempts.exists() else "x")
    if os.environ.get("FAKE_STOP_ONCE") and config.train.max_minutes and \
            len(attempts.read_text()) == 1:
        (workdir / "checkpoints" / "1").mkdir(parents=True, exist_ok=True)
        return
    miou = 0.5 + 0.01 * config.seed
    (workdir / "eval.json").write_text(json.dumps(
        {"miou": miou, "iou": {"a": miou, "b": 1 - miou}, "num_images": 2,
         "attempts": len(attempts.read_text())}))


if __name__ == "__main__":
    sys.exit(sweep_cli.main(sys.argv[1:], run_fn=fake_run))
