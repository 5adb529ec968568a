"""Embeds images with an egossl encoder folder the way a PyTorch user would:
the model is built from config.json's data (library, model_name,
model_kwargs) as docs/EXPORT.md shows, never from code in the folder, its
state dict loaded from model.safetensors, then model(images). Writes
{"embeddings": ...} to a safetensors file.
"""
import json
import os
import sys

import torch
from safetensors.torch import load_file, save_file

images_path, out_path, folder = os.path.abspath(sys.argv[1]), os.path.abspath(sys.argv[2]), sys.argv[3]
cfg = json.load(open(os.path.join(folder, "config.json")))
if cfg["library"] == "timm":
    import timm

    model = timm.create_model(cfg["model_name"], pretrained=False, num_classes=0, **cfg["model_kwargs"])
elif cfg["library"] == "torchvision":
    import torchvision

    model = getattr(torchvision.models, cfg["model_name"])(weights=None)
    model.fc = torch.nn.Identity()
else:
    sys.exit(f"unknown library {cfg['library']!r}")
model.load_state_dict(load_file(os.path.join(folder, "model.safetensors")))
model.eval()
with torch.no_grad():
    emb = model(load_file(images_path)["images"])
save_file({"embeddings": emb.contiguous()}, out_path)
