"""Writes .pth checkpoints in the public layouts egossl imports, from
randomly initialised timm / torchvision models, and the embeddings those
models give for a fixed image batch:
- dino.pth: a DINO training checkpoint (student under `module.`, teacher
  with `backbone.` / `head.` prefixes), ViT-S/16;
- mae.pth: {"model": timm ViT-S/16 keys + decoder keys + mask_token};
- mvp.pth: {"model": ...} as MVP saves it, from a ViT-S/16 with MVP's
  `vit_s16` facts (mvp/backbones/vit.py): 12 heads of width 32, LayerNorm
  eps 1e-6, the CLS token after the final norm;
- r3m.pth: {"r3m": {"module.convnet.*" ResNet-50, "module.lang_rew.*"}}.
"""
import argparse
import sys

import timm
import torch
import torchvision
from safetensors.torch import load_file, save_file

out = sys.argv[1]
images = load_file(sys.argv[2])["images"]
torch.manual_seed(5)
refs = {}

vit = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0, img_size=images.shape[-1]).eval()
with torch.no_grad():
    vit.pos_embed.normal_(0, 0.5)
    vit.cls_token.normal_(0, 0.5)
    refs["dino"] = vit(images)
sd = vit.state_dict()
head = {"mlp.0.weight": torch.randn(8, 384), "last_layer.weight_v": torch.randn(16, 8)}
torch.save({
    "student": {**{"module.backbone." + k: v + 1 for k, v in sd.items()}, **{"module.head." + k: v for k, v in head.items()}},
    "teacher": {**{"backbone." + k: v for k, v in sd.items()}, **{"head." + k: v for k, v in head.items()}},
    "epoch": 3,
    "args": argparse.Namespace(arch="vit_small", patch_size=16),  # as DINO's training checkpoints store it
}, f"{out}/dino.pth")

mae = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0, img_size=images.shape[-1]).eval()
with torch.no_grad():
    mae.pos_embed.normal_(0, 0.5)
    refs["mae"] = mae(images)
decoder = {"mask_token": torch.zeros(1, 1, 512), "decoder_embed.weight": torch.randn(512, 384), "decoder_blocks.0.norm1.weight": torch.ones(512), "decoder_pred.weight": torch.randn(768, 512)}
torch.save({"model": {**mae.state_dict(), **decoder}, "epoch": 7}, f"{out}/mae.pth")

mvp = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0, num_heads=12, img_size=images.shape[-1]).eval()
with torch.no_grad():
    mvp.pos_embed.normal_(0, 0.5)
    mvp.cls_token.normal_(0, 0.5)
    refs["mvp"] = mvp(images)
torch.save({"model": mvp.state_dict(), "epoch": 2}, f"{out}/mvp.pth")

r3m = torchvision.models.resnet50(weights=None)
r3m.fc = torch.nn.Identity()
with torch.no_grad():
    for m in r3m.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.uniform_(0.5, 1.5)
            m.bias.normal_(0, 0.1)
r3m.eval()
with torch.no_grad():
    refs["r3m"] = r3m(images)
torch.save({"r3m": {**{"module.convnet." + k: v for k, v in r3m.state_dict().items()}, "module.lang_rew.0.weight": torch.randn(4, 4)}}, f"{out}/r3m.pth")

save_file({k: v.contiguous() for k, v in refs.items()}, f"{out}/reference.safetensors")
