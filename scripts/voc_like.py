#!/usr/bin/env python3
"""A small folder in PASCAL VOC 2012's layout, for `egossl segscore --voc`
and `--images/--labels` without the 2 GB download: coloured discs and boxes
on a noisy table, off-centre and at the borders, each image's
SegmentationClass map holding VOC class ids with VOC's 5-pixel void (255)
band along every object boundary; 8 images listed in
ImageSets/Segmentation/val.txt and 2 that are not.

    python3 scripts/voc_like.py OUT      (the venv's python: numpy, Pillow)
"""
import os
import sys

import numpy as np
from PIL import Image


def main(out):
    rng = np.random.default_rng(0)
    for sub in ["JPEGImages", "SegmentationClass", "ImageSets/Segmentation"]:
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    palette = [(c * 37 % 256, c * 91 % 256, c * 53 % 256)[i] for c in range(256) for i in range(3)]
    val = []
    for i in range(10):
        w, h = int(rng.integers(300, 500)), int(rng.integers(240, 400))
        image = (rng.normal(0, 18, (h, w, 3)) + np.array([120, 110, 100])).clip(0, 255)
        labels = np.zeros((h, w), np.uint8)
        yy, xx = np.mgrid[0:h, 0:w]
        for k in range(int(rng.integers(1, 4))):
            cls = int(rng.integers(1, 21))
            cx, cy = rng.uniform(0.05, 0.95) * w, rng.uniform(0.05, 0.95) * h
            r = rng.uniform(0.08, 0.25) * min(w, h)
            disc = (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
            box = (abs(xx - cx) < r) & (abs(yy - cy) < r * 0.7)
            inside = disc if k % 2 == 0 else box
            image[inside] = rng.uniform(0, 255, 3)
            labels[inside] = cls
        boundary = np.zeros_like(labels, bool)
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                boundary |= np.roll(np.roll(labels, dy, 0), dx, 1) != labels
        labels[boundary] = 255
        name = f"2007_{i:06d}"
        Image.fromarray(image.astype(np.uint8)).save(os.path.join(out, "JPEGImages", f"{name}.jpg"), quality=92)
        indexed = Image.fromarray(labels, "P")
        indexed.putpalette(palette)
        indexed.save(os.path.join(out, "SegmentationClass", f"{name}.png"))
        if i < 8:
            val.append(name)
    with open(os.path.join(out, "ImageSets", "Segmentation", "val.txt"), "w") as f:
        f.write("\n".join(val) + "\n")
    print(f"wrote {out}: 10 images, {len(val)} in val.txt")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
