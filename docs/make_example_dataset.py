"""Write a small folder dataset the way a robot team's own data often looks (docs/DATA.md):

    ROOT/images/train/0.png  ROOT/masks/train/0_l.png   (index masks, suffix '_l')
    ROOT/images/val/...      ROOT/masks/val/...         (no test split)

The pictures are the built-in synthetic street scenes relabelled to the 8 classes of
``configs/classes_example.yaml``; some images are RGBA PNGs and some JPEGs, as in real folders.

    python docs/make_example_dataset.py /tmp/ground8 [--train 32] [--val 8] [--size 192,256]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from sfs_jax.data.synthetic import render_scene

# SFS class id -> ground8 id (configs/classes_example.yaml); 255 (ignore) stays.
SFS_TO_GROUND8 = {0: 0, 1: 1, 2: 2, 3: 3, 4: 3, 5: 4, 6: 3, 7: 5, 8: 6, 9: 7, 10: 7}


def write_dataset(root: str | Path, counts: dict[str, int], size: tuple[int, int] = (192, 256),
                  seed: int = 0, suffix: str = "_l") -> Path:
    root = Path(root)
    lut = np.full(256, 255, np.uint8)
    for src, dst in SFS_TO_GROUND8.items():
        lut[src] = dst
    for split, count in counts.items():
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "masks" / split).mkdir(parents=True, exist_ok=True)
        for i in range(count):
            scene = render_scene(seed, i, size, split)
            rgb, label = scene["image"], lut[scene["label"]]
            if i % 5 == 4:  # a JPEG photo
                cv2.imwrite(str(root / "images" / split / f"{i}.jpg"), rgb[..., ::-1])
            elif i % 4 == 3:  # an RGBA PNG (alpha is dropped when read)
                alpha = np.full((*rgb.shape[:2], 1), 255, np.uint8)
                Image.fromarray(np.concatenate([rgb, alpha], -1), "RGBA").save(
                    root / "images" / split / f"{i}.png")
            else:
                Image.fromarray(rgb).save(root / "images" / split / f"{i}.png")
            Image.fromarray(label, "L").save(root / "masks" / split / f"{i}{suffix}.png")
    return root


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("root")
    p.add_argument("--train", type=int, default=32)
    p.add_argument("--val", type=int, default=8)
    p.add_argument("--size", default="192,256", help="h,w")
    args = p.parse_args()
    h, w = (int(v) for v in args.size.split(","))
    root = write_dataset(args.root, {"train": args.train, "val": args.val}, (h, w))
    print(f"wrote {args.train} train and {args.val} val images with '_l' masks under {root}")


if __name__ == "__main__":
    main()
