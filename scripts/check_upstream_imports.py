"""Checks `egossl import` + `egossl embed` against each upstream project's
own model code, not against timm: DINO (`vision_transformer.py`, a released
backbone dict and a training checkpoint whose student is DDP-prefixed), MAE
(`models_mae.py`), MVP (`mvp/backbones/vit.py`, 12 heads in its ViT-S) and
R3M (`r3m/models/models_r3m.py`, which takes pixels in [0, 255]).

For each: build the upstream model with its own classes at random init,
save the checkpoint as the upstream training code saves it, convert it with
docs/EXPORT.md's converter line, import and embed it with egossl, and
compare with the upstream forward on the same pixels. Prints one line per
checkpoint (max |difference| and the largest |entry|) and writes
OUT/upstream_imports.json. The checkouts are arguments because CI cannot
reach GitHub; run it wherever they are:

    .deps/venv/bin/python scripts/check_upstream_imports.py --out /tmp/up \
        --dino DINO_CHECKOUT --mae MAE_CHECKOUT --mvp MVP_CHECKOUT --r3m R3M_CHECKOUT

Four shims, none about the maths: R3M's model file is loaded without its
package's `__init__` (which imports hydra for the checkpoint downloader);
timm >= 0.9's `Block` no longer takes `qk_scale` (MAE passes None, the
default); NumPy >= 1.24 has no `np.float` (MAE's sin-cos positions use it
as `float`); MVP's `iopath` path manager is only used to open files.
"""
import argparse
import importlib.util
import json
import os
import subprocess
import sys
import types

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file

SIZE, FRAME = 224, 256  # egossl's eval resizes the short side to 256, then centre-crops 224
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def load_module(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def perturb_(model):
    """Random init leaves the CLS token and positions near zero: make them matter."""
    with torch.no_grad():
        for name in ("cls_token", "pos_embed"):
            p = getattr(model, name, None)
            if p is not None and p.requires_grad:
                p.normal_(0, 0.5)


def dino(checkout):
    sys.path.insert(0, checkout)
    vits = load_module("vision_transformer", os.path.join(checkout, "vision_transformer.py"))
    sys.path.remove(checkout)
    backbone = vits.vit_small(patch_size=16).eval()
    perturb_(backbone)
    head = vits.DINOHead(384, 64)

    class MultiCrop(torch.nn.Module):  # main_dino.py's utils.MultiCropWrapper holds `backbone` and `head`
        def __init__(self, backbone, head):
            super().__init__()
            self.backbone, self.head = backbone, head

    teacher = MultiCrop(backbone, head)
    student = {"module." + k: v + 1 for k, v in MultiCrop(backbone, head).state_dict().items()}  # DDP-wrapped
    training = {"student": student, "teacher": teacher.state_dict(), "epoch": 3,
                "args": argparse.Namespace(arch="vit_small", patch_size=16)}
    forward = lambda x: backbone(normalise(x))
    return [("dino_backbone", backbone.state_dict(), "dino", forward), ("dino_training", training, "dino", forward)]


def mae(checkout):
    import timm.models.vision_transformer as tv

    class Block(tv.Block):
        def __init__(self, *args, qk_scale=None, **kwargs):
            assert qk_scale is None
            super().__init__(*args, **kwargs)

    tv.Block = Block
    np.float = float
    sys.path.insert(0, checkout)
    models_mae = load_module("models_mae", os.path.join(checkout, "models_mae.py"))
    sys.path.remove(checkout)
    from functools import partial
    model = models_mae.MaskedAutoencoderViT(img_size=SIZE, patch_size=16, embed_dim=384, depth=12, num_heads=6,
                                            decoder_embed_dim=128, decoder_depth=1, decoder_num_heads=4, mlp_ratio=4,
                                            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6)).eval()
    perturb_(model)
    checkpoint = {"model": model.state_dict(), "epoch": 7}  # main_pretrain.py's misc.save_model
    forward = lambda x: model.forward_encoder(normalise(x), 0.0)[0][:, 0]
    return [("mae", checkpoint, "mae", forward)]


def mvp(checkout):
    iopath = types.ModuleType("iopath")
    file_io = types.ModuleType("iopath.common.file_io")
    file_io.PathManagerFactory = types.SimpleNamespace(get=lambda: types.SimpleNamespace(exists=os.path.exists, open=open))
    sys.modules.setdefault("iopath", iopath)
    sys.modules.setdefault("iopath.common", types.ModuleType("iopath.common"))
    sys.modules.setdefault("iopath.common.file_io", file_io)
    vit = load_module("mvp_vit", os.path.join(checkout, "mvp", "backbones", "vit.py"))
    model, _ = vit.vit_s16("none", img_size=SIZE)
    model.eval()
    perturb_(model)
    checkpoint = {"model": model.state_dict(), "epoch": 2}
    forward = lambda x: model(normalise(x))
    # The control that shows the check can fail: the same file read as MAE's layout gets 6 heads of 64.
    return [("mvp", checkpoint, "mvp", forward), ("mvp_read_as_mae", checkpoint, "mae", forward)]


def r3m(checkout):
    # r3m/__init__.py pulls in hydra and omegaconf for its loaders: load the model file under a bare package instead.
    package = types.ModuleType("r3m")
    package.__path__ = [os.path.join(checkout, "r3m")]
    sys.modules["r3m"] = package
    package.utils = load_module("r3m.utils", os.path.join(checkout, "r3m", "utils", "__init__.py"))
    R3M = load_module("r3m.models.models_r3m", os.path.join(checkout, "r3m", "models", "models_r3m.py")).R3M
    rep = torch.nn.DataParallel(R3M("cpu", 1e-4, 1024, size=50, langweight=0.0))
    with torch.no_grad():  # BatchNorm at init is the identity: give its statistics something to do
        for m in rep.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    rep.eval()
    checkpoint = {"r3m": rep.state_dict()}  # r3m/r3m_base.py saves {"r3m": DataParallel's state dict, ...}
    forward = lambda x: rep(x * 255.0)  # R3M's forward takes [0, 255] and normalises itself
    return [("r3m", checkpoint, "r3m", forward)]


def normalise(x):
    return (x - MEAN) / STD


def converter_command():
    with open("docs/EXPORT.md") as f:
        return next(l for l in f.read().splitlines() if l.startswith(".deps/venv/bin/python -c") and "save_file" in l)


def run(*args):
    done = subprocess.run(list(args), capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(args)}: exit {done.returncode}\n{done.stderr}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--egossl", default="target/release/egossl")
    for name in ("dino", "mae", "mvp", "r3m"):
        p.add_argument(f"--{name}", help=f"a checkout of the {name} repository")
    p.add_argument("--images", type=int, default=4)
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (args.images, FRAME, FRAME, 3), dtype=torch.uint8)
    images = os.path.join(args.out, "images")
    os.makedirs(images, exist_ok=True)
    for i, frame in enumerate(frames):
        Image.fromarray(frame.numpy()).save(os.path.join(images, f"{i}.png"))
    at = (FRAME - SIZE) // 2
    pixels = frames[:, at:at + SIZE, at:at + SIZE].permute(0, 3, 1, 2).float() / 255.0  # egossl's crop of the same files

    builders = {"dino": dino, "mae": mae, "mvp": mvp, "r3m": r3m}
    results = {}
    for name, build in builders.items():
        checkout = getattr(args, name)
        if not checkout:
            continue
        for label, checkpoint, layout, forward in build(checkout):
            pth = os.path.join(args.out, f"{label}.pth")
            torch.save(checkpoint, pth)
            st = os.path.join(args.out, f"{label}.safetensors")
            run("bash", "-c", converter_command().replace("IN.pth", pth).replace("OUT.safetensors", st))
            folder = os.path.join(args.out, f"{label}_encoder")
            run(args.egossl, "import", layout, st, "--out", folder, "--overwrite")
            embedded = os.path.join(args.out, f"{label}_embed.safetensors")
            run(args.egossl, "embed", folder, "--images", images, "--out", embedded)
            ours = load_file(embedded)["embeddings"]
            with torch.no_grad():
                theirs = forward(pixels).float()
            diff = (ours - theirs).abs().max().item()
            scale = theirs.abs().max().item()
            with open(os.path.join(folder, "config.json")) as f:
                heads = json.load(f).get("model", {}).get("num_heads")
            results[label] = {"layout": layout, "max_abs_diff": diff, "max_abs_entry": scale, "dim": theirs.shape[1], "num_heads": heads}
            print(f"{label:14s} {layout:5s} dim {theirs.shape[1]:5d}  max |egossl - upstream| {diff:.2e}  (largest |entry| {scale:.2f}, relative {diff / scale:.1e})")
    with open(os.path.join(args.out, "upstream_imports.json"), "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
