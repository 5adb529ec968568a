"""Embeds images with an egossl encoder folder the way a timm user would:
`timm.create_model("local-dir:FOLDER", pretrained=True)` with no other code
(docs/EXPORT.md's first example), then model(images). Writes the embeddings
and the eval transform timm resolves from the folder's pretrained_cfg
(resize short side, crop size, mean, std) to a safetensors file.
"""
import os
import sys

import timm
import torch
import torchvision.transforms as T
from safetensors.torch import load_file, save_file

images_path, out_path, folder = os.path.abspath(sys.argv[1]), os.path.abspath(sys.argv[2]), sys.argv[3]
model = timm.create_model("local-dir:" + folder, pretrained=True).eval()
transform = timm.data.create_transform(**timm.data.resolve_data_config({}, model=model))
resize = next(t for t in transform.transforms if isinstance(t, T.Resize))
crop = next(t for t in transform.transforms if isinstance(t, T.CenterCrop))
norm = next(t for t in transform.transforms if isinstance(t, T.Normalize))
with torch.no_grad():
    emb = model(load_file(images_path)["images"])
save_file({
    "embeddings": emb.contiguous(),
    "resize": torch.tensor([resize.size if isinstance(resize.size, int) else resize.size[0]]),
    "crop": torch.tensor(list(crop.size)),
    "mean": norm.mean.float(),
    "std": norm.std.float(),
}, out_path)
