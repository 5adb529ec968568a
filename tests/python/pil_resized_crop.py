"""The loader's crop + resize as torchvision's RandomResizedCrop does it on
a PIL image: torchvision.transforms.functional.resized_crop with PIL's
bicubic or bilinear filter. Reads `image` (H x W x 3 uint8) and `boxes`
(rows of x, y, w, h, size, bicubic 0/1); writes `crop{i}` (size x size x 3
uint8) for each row.
"""
import sys

import numpy as np
import torchvision.transforms.functional as F
from PIL import Image
from safetensors.torch import load_file, save_file
import torch

inputs = load_file(sys.argv[1])
image = Image.fromarray(inputs["image"].numpy())
out = {}
for i, (x, y, w, h, size, bicubic) in enumerate(inputs["boxes"].tolist()):
    mode = F.InterpolationMode.BICUBIC if bicubic else F.InterpolationMode.BILINEAR
    crop = F.resized_crop(image, top=y, left=x, height=h, width=w, size=[size, size], interpolation=mode)
    out[f"crop{i}"] = torch.from_numpy(np.asarray(crop).copy())
save_file(out, sys.argv[2])
