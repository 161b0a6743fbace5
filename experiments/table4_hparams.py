"""Table 4 of the paper: sensitivity to the learning rate, the weight decay and the decay power.

One factor at a time around the paper's best (lr 0.01, weight decay 5e-4, power 0.9) on BiSeNet +
DCRM: 7 settings × 5 seeds = 35 runs.

    python -m sfs_jax.sweep experiments/table4_hparams.py --set data.root=/data/sfs
"""


def get_sweep():
    return {
        "name": "table4_hparams",
        "description": "one-factor-at-a-time learning rate / weight decay / power, BiSeNet + DCRM",
        "base": "configs/sfs_paper.py",
        "fixed": {"model.name": "bisenet", "model.dcrm.enabled": True},
        "one_at_a_time": {
            "centre": {"train.lr": 0.01, "train.weight_decay": 5e-4, "train.power": 0.9},
            "vary": {"train.lr": [0.1, 0.01, 0.001],
                     "train.weight_decay": [5e-5, 5e-4, 5e-3],
                     "train.power": [0.85, 0.9, 0.95]},
        },
        "seeds": [0, 1, 2, 3, 4],
        "group_by": ["train.lr", "train.weight_decay", "train.power"],
    }
