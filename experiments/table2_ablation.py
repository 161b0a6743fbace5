"""Table 2 of the paper: what each part of DCRM brings, on BiSeNet, five seeds each.

Rows: the vanilla network; DCRM (dynamic per-pixel filter + ASN); the same pooling path with a
static filter (one learned C×C matrix shared by all pixels); DCRM without ASN.

    python -m sfs_jax.sweep experiments/table2_ablation.py --set data.root=/data/sfs   # 20 runs
"""


def get_sweep():
    dcrm = {"model.dcrm.enabled": True, "model.dcrm.filter": "dynamic", "model.dcrm.asn": True}
    return {
        "name": "table2_ablation",
        "description": "DCRM ablation on BiSeNet: static filter, no ASN",
        "base": "configs/sfs_paper.py",
        "fixed": {"model.name": "bisenet"},
        # Labelled entries: the label names the row and the run folder.
        "runs": {
            "vanilla": {"model.dcrm.enabled": False},
            "DCRM": dcrm,
            "static filter": {**dcrm, "model.dcrm.filter": "static"},
            "DCRM without ASN": {**dcrm, "model.dcrm.asn": False},
        },
        "seeds": [0, 1, 2, 3, 4],
        "group_by": None,  # one row per labelled entry
    }
