"""Table 1 of the paper: three real-time networks, each without and with DCRM, five seeds each.

    python -m sfs_jax.sweep experiments/table1_dcrm.py --set data.root=/data/sfs   # 30 runs

See experiments/README.md for reduced budgets (synthetic scenes, CamVid).
"""

NETWORKS = {"bisenet": "BiSeNet", "swiftnet": "SwiftNet", "afpnet": "AFPNet"}


def get_sweep():
    return {
        "name": "table1_dcrm",
        "description": "vanilla vs DCRM for BiSeNet V1, SwiftNet and AFPNet (ResNet-18)",
        "base": "configs/sfs_paper.py",
        "grid": {"model.name": list(NETWORKS), "model.dcrm.enabled": [False, True]},
        "seeds": [0, 1, 2, 3, 4],
        "group_by": ["model.name", "model.dcrm.enabled"],
        "display": {"model.name": NETWORKS,
                    "model.dcrm.enabled": {False: "vanilla", True: "DCRM"}},
    }
