"""Table 2 in the paper's data regime: BiSeNet vanilla vs DCRM on a fixed training set, seed-paired.

The paper trains on 1,251 images and validates on 355. Here the training set is a fixed set of
1,251 synthetic scenes (``data.source=synthetic``: an epoch is a shuffled pass over them), val a
fixed set of 355 (``data.synthetic_val_count``), and test Table 2's own 256 test scenes
(``data.synthetic_test_count``), so test figures compare with ``table2_synthetic.py``'s. Everything
else is that sweep's base (``configs/synthetic_bench.py``: 128×192, scale 0.75–1.5, flip, batch
8) at its budget of 3,200 steps, about 20 passes over each scene (the paper's recipe makes about
480). Validation and checkpoints both every 200 steps, so every checkpoint that can be "best"
has been evaluated. For a given seed both rows start from the same weights and see the same
scenes in the same order.

The pilot, the seed-0 pair, with its val curves (a run is about 2–2.5 h on a 2-core CPU);
``--archive`` copies each finished run's small files (config, evaluations, metrics; no
checkpoints) into a folder under git as it finishes:

    python -m sfs_jax.sweep experiments/table2_regime.py --workdir W/table2_regime \\
        --only seed=0 --set train.progress=False --no-progress --eval-split test \\
        --archive docs/results/table2_regime/runs
    python -m sfs_jax.studies.budget W/table2_regime/vanilla/seed=0 W/table2_regime/DCRM/seed=0 \\
        --labels vanilla DCRM --out docs/results/table2_regime/pilot

The distance diagnostic needs the checkpoints, which the archive does not keep: run it on the
workdirs before they go,

    python -m sfs_jax.studies.distance W/table2_regime/vanilla/seed=0 W/table2_regime/DCRM/seed=0 \
        --split val --out docs/results/table2_regime/distance

The other pairs: ``--only seed=1`` and ``--only seed=2`` (or no ``--only``; archived runs are
not retrained), a longer budget with ``--set train.steps=N`` (chosen on val by the doubling
rule, in a new ``--workdir``), then the paired intervals:

    python -m sfs_jax.studies.stats docs/results/table2_regime/runs --baseline vanilla --split test
"""


def get_sweep():
    return {
        "name": "table2_regime",
        "description": "vanilla vs DCRM on BiSeNet, fixed 1,251 train / 355 val synthetic "
                       "scenes at 128x192 (Table 2's 256 test scenes), seed-paired",
        "base": "configs/synthetic_bench.py",
        "fixed": {"model.name": "bisenet", "data.source": "synthetic",
                  "data.synthetic_count": 1251, "data.synthetic_val_count": 355,
                  "data.synthetic_test_count": 256, "train.steps": 3200,
                  "train.eval_every": 200, "train.checkpoint_every": 200, "train.keep": 2},
        "runs": {
            "vanilla": {"model.dcrm.enabled": False},
            "DCRM": {"model.dcrm.enabled": True, "model.dcrm.filter": "dynamic",
                     "model.dcrm.asn": True},
        },
        "seeds": [0, 1, 2],
        "group_by": None,
    }
