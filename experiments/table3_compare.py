"""Table 3 of the paper: the SFS networks against published segmentation networks.

Rows: BiSeNet, SwiftNet and AFPNet with DCRM (the paper's SFS networks), and the comparison networks
SegNet, an Inception-v3 segmenter (FCN-8s construction) and Seq ERF-PSPNet, each without DCRM as
published, and each with DCRM to show what the module adds to them. Five seeds each.

    python -m sfs_jax.sweep experiments/table3_compare.py --set data.root=/data/sfs   # 45 runs
"""

SFS_NETS = ("bisenet", "swiftnet", "afpnet")
COMPARISON_NETS = ("segnet", "inception_fcn", "erfpspnet")


def get_sweep():
    runs = {f"{name} + DCRM": {"model.name": name, "model.dcrm.enabled": True}
            for name in SFS_NETS}
    for name in COMPARISON_NETS:
        runs[name] = {"model.name": name, "model.dcrm.enabled": False}
        runs[f"{name} + DCRM"] = {"model.name": name, "model.dcrm.enabled": True}
    return {
        "name": "table3_compare",
        "description": "SFS networks (with DCRM) against SegNet, Inception-FCN, Seq ERF-PSPNet",
        "base": "configs/sfs_paper.py",
        "runs": runs,
        "seeds": [0, 1, 2, 3, 4],
        "group_by": None,  # one row per labelled entry
    }
