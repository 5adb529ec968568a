"""One DINO training step in PyTorch, as the reference for egossl's.

Reads the student weights, crops, centre and hyperparameters written by
tests/pytorch_parity.rs; builds the backbone with timm (loading the egossl
weights by their own names, strict) and the DINO head from the paper's
definition; computes the loss, the gradients, DINO's per-tensor clipping,
one torch.optim.AdamW step with DINO's two parameter groups, the teacher
EMA and the centre update; writes all of it to a safetensors file.
"""
import json
import sys

import timm
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

inputs, out_path = load_file(sys.argv[1]), sys.argv[2]
hp = json.loads(sys.argv[3])
torch.manual_seed(0)

backbone = timm.create_model(hp["timm_name"], pretrained=False, num_classes=0, img_size=hp["img_size"], drop_path_rate=0.0)
backbone.load_state_dict({k[len("backbone."):]: v for k, v in inputs.items() if k.startswith("backbone.")}, strict=True)
head = {k[len("head."):]: v.clone().requires_grad_(True) for k, v in inputs.items() if k.startswith("head.")}
if hp["norm_last_layer"]:
    head["last_layer.weight_g"].requires_grad_(False)


def head_forward(x):
    for i in (0, 2, 4):
        x = F.linear(x, head[f"mlp.{i}.weight"], head[f"mlp.{i}.bias"])
        if i != 4:
            x = F.gelu(x)
    x = F.normalize(x, dim=-1, p=2)
    v = head["last_layer.weight_v"]
    w = head["last_layer.weight_g"] * v / v.norm(dim=1, keepdim=True)
    return F.linear(x, w)


n_crops = hp["n_crops"]
crops = [inputs[f"crop.{i}"] for i in range(n_crops)]
center = inputs["center"]
student_out = head_forward(backbone(torch.cat(crops)))
with torch.no_grad():
    teacher_out = head_forward(backbone(torch.cat(crops[:2])))

# The DINO loss: cross-entropy of the centred, sharpened teacher against the
# student, over every (teacher view, student view) pair with different views.
q = F.softmax((teacher_out - center) / hp["teacher_temp"], dim=-1).chunk(2)
log_p = F.log_softmax(student_out / hp["student_temp"], dim=-1).chunk(n_crops)
pairs = [(a, b) for a in range(2) for b in range(n_crops) if a != b]
loss = sum((-q[a] * log_p[b]).sum(-1).mean() for a, b in pairs) / len(pairs)
loss.backward()

named = [("backbone." + k, p) for k, p in backbone.named_parameters()] + [("head." + k, p) for k, p in head.items() if p.requires_grad]
out = {"loss": loss.detach().reshape(1)}
for name, p in named:
    out["grad." + name] = p.grad.clone()
    norm = p.grad.norm()
    coef = hp["clip_grad"] / (norm + 1e-6)
    if coef < 1:
        p.grad.mul_(coef)

decay = [p for n, p in named if not (n.endswith(".bias") or p.dim() <= 1)]
no_decay = [p for n, p in named if n.endswith(".bias") or p.dim() <= 1]
opt = torch.optim.AdamW([{"params": decay, "weight_decay": hp["weight_decay"]}, {"params": no_decay, "weight_decay": 0.0}], lr=hp["lr"], betas=(0.9, 0.999), eps=1e-8)
opt.step()

m = hp["momentum"]
for name, p in named:
    out["student." + name] = p.detach().clone()
    out["teacher." + name] = (inputs[name] * m + p.detach() * (1 - m)).contiguous()
c = hp["center_momentum"]
out["center"] = center * c + teacher_out.mean(0, keepdim=True) * (1 - c)
save_file({k: v.contiguous() for k, v in out.items()}, out_path)
