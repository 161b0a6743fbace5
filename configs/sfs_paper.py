"""The paper's full recipe on a user's 11-class SFS folder dataset (1280×640 frames).

Layout expected under data.root (docs/DATA.md): images/<split>/*.png|jpg and masks/<split>/*.png
(index masks with the 11 SFS class ids, 255 = ignore), splits train / val / test; the final
evaluation is on test (eval.split): without a test split pass --config.eval.split=val. An empty
model.pretrained trains from scratch and says so (the paper starts from ImageNet ResNet-18).

    python -m sfs_jax.train --config configs/sfs_paper.py --config.data.root=/data/sfs \
        --config.model.pretrained=/weights/resnet18.pth --workdir runs/bisenet_dcrm
"""

from sfs_jax.config import base_config


def get_config():
    c = base_config()
    c.model.name = "bisenet"
    c.model.dcrm.enabled = True
    c.model.dcrm.pool = 20
    c.model.scratch_warning = ("the paper's recipe starts from ImageNet ResNet-18 weights "
                               "(torchvision resnet18): --config.model.pretrained=PATH.pth")
    c.data.source = "folder"
    c.data.root = ""  # set with --config.data.root=/path/to/sfs
    c.data.classes = "sfs"
    c.data.scale_range = (0.5, 2.0)
    c.data.crop = (640, 640)
    c.data.flip = 0.5
    c.data.batch_size = 12
    c.data.num_workers = 4
    c.train.steps = 50_000
    c.train.warmup = 1_000
    c.train.lr = 0.01
    c.train.momentum = 0.9
    c.train.weight_decay = 5e-4
    c.train.power = 0.9
    c.train.loss = "ohem"
    c.train.log_every = 50
    c.train.eval_every = 5_000
    c.train.checkpoint_every = 1_000
    c.train.keep = 3
    c.eval.split = "test"
    return c
