"""PyTorch eager reference of one egossl training step, for
`egossl bench step --reference`.

egossl passes the recipe (as JSON) and the batch shapes. This script builds
the same networks with timm (ViT) or torchvision (ResNet), writes the loss
from each paper's definition (DINO: multi-crop cross-entropy against the
centred, sharpened teacher, optional KoLeo; MAE: random masking, a
transformer decoder, per-patch MSE on the masked patches; R3M: the
time-contrastive, language-reward and sparsity terms), and steps it with
torch.optim.AdamW over two parameter groups (no decay on biases and 1-D
parameters), the recipe's clipping and, for DINO, the EMA teacher and the
centre, written as the DINO authors' loop does. Inputs are random tensors
of the recipe's shapes, made once. It times `steps` steps after `warmup`
and prints one JSON line: median / min / max seconds, peak RSS and peak
CUDA memory. `spec["precision"]` (fp32, bf16, fp16) overrides the recipe's
(egossl runs it eager at fp32 and at bf16 autocast), and `spec["compile"]`
runs the forward and loss through `torch.compile` (inductor; its
compilation happens in the warm-up steps, which are not timed).
"""
import functools
import json
import statistics
import sys
import time

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from timm.models.vision_transformer import Block

spec = json.loads(sys.argv[1])
recipe = spec["recipe"]
objective, model_cfg, optim_cfg = recipe["objective"], recipe["model"], recipe["optim"]
device = torch.device(spec["device"])
torch.set_num_threads(spec["threads"])
torch.manual_seed(0)
batch = recipe["data"]["batch_size"]
precision = spec.get("precision") or recipe["run"]["precision"]
autocast_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
if precision == "fp16" and device.type != "cuda":
    autocast_dtype = None  # no fp16 autocast on CPU: fp32, as egossl


def backbone(drop_path):
    if spec["timm_name"]:
        return timm.create_model(
            spec["timm_name"], pretrained=False, num_classes=0, img_size=model_cfg["img_size"],
            patch_size=model_cfg["patch_size"], drop_path_rate=drop_path, dynamic_img_size=True,
        )
    net = getattr(torchvision.models, model_cfg["arch"])(weights=None)
    net.fc = nn.Identity()
    return net


def views(sizes, frames):
    return [torch.randn(batch, frames, 3, s, s, device=device) for s in sizes]


class DinoHead(nn.Module):
    """MLP (GELU) to the bottleneck, L2 normalisation, weight-normalised last layer."""

    def __init__(self, dim, o):
        super().__init__()
        h, k = o["hidden_dim"], o["bottleneck_dim"]
        self.mlp = nn.Sequential(nn.Linear(dim, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, k))
        self.v = nn.Parameter(torch.randn(o["out_dim"], k) * 0.02)
        self.g = nn.Parameter(torch.ones(o["out_dim"], 1), requires_grad=not o["norm_last_layer"])

    def forward(self, x):
        x = F.normalize(self.mlp(x), dim=-1)
        return F.linear(x, self.g * self.v / self.v.norm(dim=1, keepdim=True))


class DinoNet(nn.Module):
    def __init__(self, drop_path):
        super().__init__()
        self.backbone = backbone(drop_path)
        self.head = DinoHead(self.backbone.num_features, objective)

    def forward(self, crops):
        """Backbone once per run of same-size crops, then the head on all."""
        outputs, start = [], 0
        while start < len(crops):
            end = start
            while end < len(crops) and crops[end].shape[-1] == crops[start].shape[-1]:
                end += 1
            outputs.append(self.backbone(torch.cat(crops[start:end])))
            start = end
        embeddings = torch.cat(outputs)
        return embeddings, self.head(embeddings)


def koleo(x):
    x = F.normalize(x, dim=-1)
    dots = x @ x.t()
    dots.fill_diagonal_(-2.0)
    nearest = x[dots.argmax(dim=1)]
    return -torch.log((x - nearest).norm(dim=-1) + 1e-8).mean()


class Dino:
    def __init__(self):
        self.student = DinoNet(model_cfg["drop_path"]).to(device)
        self.teacher = DinoNet(0.0).to(device)
        self.teacher.load_state_dict(self.student.state_dict())
        for p in self.teacher.parameters():
            p.requires_grad_(False)
        self.center = torch.zeros(1, objective["out_dim"], device=device)
        n_crops = objective["global_crops"] + objective["local_crops"]
        sizes = [objective["global_size"]] * objective["global_crops"] + [objective["local_size"]] * objective["local_crops"]
        self.crops = [v[:, 0] for v in views(sizes, 1)]
        assert len(self.crops) == n_crops

    def trainable(self):
        return self.student

    def loss(self):
        embeddings, student_out = self.student(self.crops)
        with torch.no_grad():
            _, teacher_out = self.teacher(self.crops[:2])
        self.teacher_out = teacher_out
        n = len(self.crops)
        q = F.softmax((teacher_out - self.center) / objective["teacher_temp"], dim=-1).chunk(2)
        log_p = F.log_softmax(student_out / objective["student_temp"], dim=-1).chunk(n)
        pairs = [(a, b) for a in range(2) for b in range(n) if a != b]
        loss = sum((-q[a] * log_p[b]).sum(-1).mean() for a, b in pairs) / len(pairs)
        if objective["koleo_weight"] > 0:
            per_crop = [koleo(e) for e in embeddings[: 2 * batch].chunk(2)]
            loss = loss + objective["koleo_weight"] * sum(per_crop) / 2
        return loss

    @torch.no_grad()
    def after_step(self):
        m = objective["momentum_teacher"]
        for q, k in zip(self.student.parameters(), self.teacher.parameters()):
            k.data.mul_(m).add_((1 - m) * q.detach().data)
        c = objective["center_momentum"]
        self.center = self.center * c + self.teacher_out.float().mean(0, keepdim=True) * (1 - c)


def sincos(dim, grid):
    """MAE's fixed 2-D sin-cos table with a zero CLS slot, [1, 1 + grid^2, dim]."""
    omega = 1.0 / 10000 ** (torch.arange(dim // 4, dtype=torch.float64) / (dim // 4))
    rows, cols = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    parts = []
    for pos in (cols.flatten(), rows.flatten()):
        angle = pos[:, None].double() * omega[None]
        parts += [angle.sin(), angle.cos()]
    table = torch.cat([torch.zeros(1, dim, dtype=torch.float64), torch.cat(parts, 1)]).float()
    return table[None]


class Mae(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = backbone(model_cfg["drop_path"])
        self.patch = model_cfg["patch_size"]
        grid = model_cfg["img_size"] // self.patch
        dim, d = self.encoder.num_features, objective["decoder_dim"]
        self.pos = nn.Parameter(sincos(dim, grid), requires_grad=False)
        self.decoder_embed = nn.Linear(dim, d)
        self.mask_token = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.decoder_pos = nn.Parameter(sincos(d, grid), requires_grad=False)
        self.decoder_blocks = nn.ModuleList([Block(d, objective["decoder_heads"], 4.0, qkv_bias=True, norm_layer=functools.partial(nn.LayerNorm, eps=1e-6)) for _ in range(objective["decoder_depth"])])
        self.decoder_norm = nn.LayerNorm(d, eps=1e-6)
        self.decoder_pred = nn.Linear(d, self.patch * self.patch * 3)
        self.encoder.pos_embed.requires_grad_(False)
        self.to(device)
        self.images = views([model_cfg["img_size"]], 1)[0][:, 0]

    def trainable(self):
        return self

    def loss(self):
        imgs, enc = self.images, self.encoder
        x = enc.patch_embed(imgs)
        x = x.flatten(1, 2) if x.dim() == 4 else x
        x = x + self.pos[:, 1:]
        b, n, dim = x.shape
        keep = int(n * (1 - objective["mask_ratio"]))
        ids_shuffle = torch.argsort(torch.rand(b, n, device=device), dim=1)
        ids_restore = torch.argsort(ids_shuffle, dim=1)
        x = torch.gather(x, 1, ids_shuffle[:, :keep, None].expand(-1, -1, dim))
        mask = torch.ones(b, n, device=device)
        mask[:, :keep] = 0
        mask = torch.gather(mask, 1, ids_restore)
        cls = (enc.cls_token + self.pos[:, :1]).expand(b, -1, -1)
        x = enc.norm(enc.blocks(torch.cat([cls, x], 1)))
        x = self.decoder_embed(x)
        tokens = torch.cat([x[:, 1:], self.mask_token.expand(b, n + 1 - x.shape[1], -1)], 1)
        tokens = torch.gather(tokens, 1, ids_restore[:, :, None].expand(-1, -1, x.shape[2]))
        x = torch.cat([x[:, :1], tokens], 1) + self.decoder_pos
        for blk in self.decoder_blocks:
            x = blk(x)
        pred = self.decoder_pred(self.decoder_norm(x))[:, 1:]
        p, g = self.patch, imgs.shape[-1] // self.patch
        target = imgs.reshape(b, 3, g, p, g, p).permute(0, 2, 4, 3, 5, 1).reshape(b, g * g, p * p * 3)
        if objective["norm_pix_loss"]:
            target = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6) ** 0.5
        per_patch = ((pred - target) ** 2).mean(-1)
        return (per_patch * mask).sum() / mask.sum()

    def after_step(self):
        pass


class R3m(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = backbone(model_cfg["drop_path"])
        dim = self.encoder.num_features if hasattr(self.encoder, "num_features") else 2048 if model_cfg["arch"] == "resnet50" else 512
        h = objective["lang_hidden"]
        self.reward = nn.Sequential(nn.Linear(2 * dim + 384, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1))
        self.to(device)
        self.frames = views([model_cfg["img_size"]], spec["frames"])[0]
        # The frozen sentence encoder's outputs, cached (egossl caches them per caption too).
        self.sentences = torch.randn(batch, 384, device=device)

    def trainable(self):
        return self

    def loss(self):
        o = objective
        b, f = self.frames.shape[:2]
        z = self.encoder(self.frames.flatten(0, 1)).view(b, f, -1)
        e0, eg, s0, s1, s2 = z.unbind(1)
        sim = lambda a, c: -(a - c).norm(dim=-1)
        ks = range(1, o["negatives"] + 1)
        roll = lambda t, k: t.roll(k, 0)

        def nce(pos, negs):
            denominator = pos.exp() + 1e-8 + sum(n.exp() for n in negs)
            return -torch.log(pos.exp() / denominator + 1e-8)

        tcn = ((nce(sim(s2, s1), [sim(s2, s0)] + [sim(s2, roll(s2, k)) for k in ks]) + nce(sim(s1, s0), [sim(s1, s2)] + [sim(s1, roll(s0, k)) for k in ks])) / 2).mean()
        score = lambda a, c: self.reward(torch.cat([a, c, self.sentences], 1)).squeeze(1)
        lang = 0
        for positive, negative in ((eg, e0), (s1, s0), (s2, s1)):
            scores = torch.stack([score(e0, positive), score(e0, negative)] + [score(roll(e0, k), roll(positive, k)) for k in ks], 1)
            lang = lang + (scores.logsumexp(1) - scores[:, 0])
        lang = (lang / 3).mean()
        flat = z.reshape(-1, z.shape[-1])
        l1, l2 = flat.abs().sum(-1).mean(), flat.norm(dim=-1).mean()
        return o["tcn_weight"] * tcn + o["lang_weight"] * lang + o["l1_weight"] * l1 + o["l2_weight"] * l2

    def after_step(self):
        pass


method = {"dino": Dino, "mae": Mae, "r3m": R3m}[objective["kind"]]()
named = [(n, p) for n, p in method.trainable().named_parameters() if p.requires_grad]
decay = [p for n, p in named if not (n.endswith(".bias") or p.dim() <= 1)]
no_decay = [p for n, p in named if n.endswith(".bias") or p.dim() <= 1]
optimizer = torch.optim.AdamW(
    [{"params": decay, "weight_decay": optim_cfg["weight_decay"]}, {"params": no_decay, "weight_decay": 0.0}],
    lr=optim_cfg["base_lr"], betas=tuple(optim_cfg["betas"]), eps=1e-8,
)
scaler = torch.amp.GradScaler(device.type) if precision == "fp16" and device.type == "cuda" else None
params = [p for _, p in named]


loss_of = torch.compile(method.loss) if spec.get("compile") else method.loss


def step():
    optimizer.zero_grad()
    with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
        loss = loss_of()
    if scaler:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
    else:
        loss.backward()
    if optim_cfg["clip_grad"] > 0:
        # DINO's per-tensor clipping, as its utils.clip_gradients writes it.
        for p in params:
            if p.grad is not None:
                coef = optim_cfg["clip_grad"] / (p.grad.norm(2) + 1e-6)
                if coef < 1:
                    p.grad.mul_(coef)
    if optim_cfg["clip_grad_global"] > 0:
        torch.nn.utils.clip_grad_norm_(params, optim_cfg["clip_grad_global"])
    loss_value = loss.item()  # every reference training loop reads its loss once per step
    if scaler:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    method.after_step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return loss_value


def peak_rss_mib():
    """VmHWM: this process's own peak (getrusage's maxrss carries the parent's across exec)."""
    with open("/proc/self/status") as status:
        kb = next(line.split()[1] for line in status if line.startswith("VmHWM:"))
    return int(kb) / 1024


seconds = []
for i in range(spec["warmup"] + spec["steps"]):
    started = time.perf_counter()
    step()
    if i >= spec["warmup"]:
        seconds.append(time.perf_counter() - started)

print(json.dumps({
    "median_s": statistics.median(seconds),
    "min_s": min(seconds),
    "max_s": max(seconds),
    "peak_rss_mib": peak_rss_mib(),
    "peak_cuda_mib": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
}))
