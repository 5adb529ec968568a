"""Embeds images with an egossl encoder folder the way a PyTorch user would:
the folder's own `load_in_pytorch` lines (the ones docs/EXPORT.md shows),
then model(images). Writes {"embeddings": ...} to a safetensors file.
"""
import os
import sys

import torch
from safetensors.torch import load_file, save_file

images_path, out_path, folder = os.path.abspath(sys.argv[1]), os.path.abspath(sys.argv[2]), sys.argv[3]
import json

os.chdir(folder)
scope = {}
exec("\n".join(json.load(open("config.json"))["load_in_pytorch"]), scope)
model = scope["model"]
with torch.no_grad():
    emb = model(load_file(images_path)["images"])
save_file({"embeddings": emb.contiguous()}, out_path)
