"""PyTorch reference of egossl's training loader, for
`egossl bench loader --reference`.

egossl passes its sample spec (as JSON), the manifest of prepared clips
and the loader settings. This script builds what a PyTorch user would: a
map-style Dataset over manifest.jsonl that decodes the wanted frames of a
clip with PyAV (seek to the keyframe before the first wanted frame, then
decode forward, frames identified by their timestamps), augments them with
torchvision.transforms.v2 on uint8 tensors, and a DataLoader with the same
number of worker processes and batch size. The augmentations follow the
spec: RandomResizedCrop (one crop shared by all frames of an item when the
spec says so, as R3M does), flip, colour jitter, grayscale, Gaussian blur
(kernel 2 ceil(3 sigma_max) + 1), solarisation, then float and ImageNet
normalisation. It checks each batch's shapes against the spec, times
`batches` batches from the first request (worker start-up included, as
egossl's count includes its threads') and prints one JSON line.
"""
import json
import math
import os
import random
import sys
import time

import av
import torch
import torchvision.transforms.v2 as T
from torch.utils.data import DataLoader, Dataset

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]


def r3m_indices(rng, length, alpha):
    """R3M's draw, 0-based [e0, eg, s0, s1, s2] (1-based bounds as in R3M's loader)."""
    start = rng.randrange(1, 1 + max(int(alpha * length), 1))
    end_lo = max(int((1 - alpha) * length) - 1, 1)
    end = rng.randrange(min(end_lo, length - 1), length)
    s1 = rng.randrange(2, length)
    s0 = rng.randrange(1, s1)
    s2 = rng.randrange(s1, length + 1)
    return [i - 1 for i in (start, end, s0, s1, s2)]


def crop_transform(crop):
    interpolation = T.InterpolationMode.BICUBIC if crop["interpolation"] == "bicubic" else T.InterpolationMode.BILINEAR
    steps = [T.RandomResizedCrop(crop["size"], scale=tuple(crop["scale"]), ratio=tuple(crop["ratio"]), interpolation=interpolation, antialias=True)]
    if crop["flip_p"] > 0:
        steps.append(T.RandomHorizontalFlip(crop["flip_p"]))
    if crop["jitter_p"] > 0:
        b, c, s, h = crop["jitter"]
        steps.append(T.RandomApply([T.ColorJitter(b, c, s, h)], p=crop["jitter_p"]))
    if crop["gray_p"] > 0:
        steps.append(T.RandomGrayscale(crop["gray_p"]))
    if crop["blur_p"] > 0:
        lo, hi = crop["blur_sigma"]
        steps.append(T.RandomApply([T.GaussianBlur(2 * math.ceil(3 * hi) + 1, sigma=(lo, hi))], p=crop["blur_p"]))
    if crop["solarize_p"] > 0:
        steps.append(T.RandomSolarize(128, p=crop["solarize_p"]))
    steps += [T.ToDtype(torch.float32, scale=True), T.Normalize(IMAGENET_MEAN, IMAGENET_STD)]
    return T.Compose(steps)


class Clips(Dataset):
    def __init__(self, manifest, sample):
        self.root = os.path.dirname(os.path.abspath(manifest))
        with open(manifest) as f:
            self.records = [json.loads(line) for line in f if line.strip()]
        self.sample = sample
        self.transforms = [crop_transform(c) for c in sample["crops"]]

    def __len__(self):
        return len(self.records)

    def frame_indices(self, record):
        draw = self.sample["frames"]
        if draw == "Single":
            return [random.randrange(record["frames"])]
        return r3m_indices(random, record["frames"], draw["R3m"]["alpha"])

    def decode(self, record, indices):
        """The frames at `indices` (any order) as uint8 [3, H, W] tensors."""
        times = {i: i / record["fps"] for i in indices}
        slack = 0.25 / record["fps"]
        wanted = sorted(set(indices))
        got = {}
        with av.open(os.path.join(self.root, record["clip"])) as container:
            stream = container.streams.video[0]
            first = times[wanted[0]]
            container.seek(int(first / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base)
                for i in wanted:
                    if i not in got and t + slack >= times[i]:
                        got[i] = frame
                if len(got) == len(wanted):
                    break
        last = got[max(got)] if got else None
        return [torch.from_numpy(got.get(i, last).to_ndarray(format="rgb24")).permute(2, 0, 1) for i in indices]

    def __getitem__(self, index):
        record = self.records[index]
        frames = self.decode(record, self.frame_indices(record))
        views = []
        for transform in self.transforms:
            if self.sample["shared_crop"]:
                views.append(transform(torch.stack(frames)))
            else:
                views.append(torch.stack([transform(f) for f in frames]))
        return views, record["caption"] if self.sample["caption"] else ""


def main():
    spec = json.loads(sys.argv[1])
    torch.manual_seed(0)
    random.seed(0)
    dataset = Clips(spec["manifest"], spec["sample"])
    loader = DataLoader(
        dataset,
        batch_size=spec["batch_size"],
        shuffle=True,
        num_workers=spec["workers"],
        drop_last=True,
        prefetch_factor=2 if spec["workers"] > 0 else None,
        persistent_workers=spec["workers"] > 0,
    )
    frames = 1 if spec["sample"]["frames"] == "Single" else 5
    shapes = [[spec["batch_size"], frames, 3, c["size"], c["size"]] for c in spec["sample"]["crops"]]
    done = 0
    start = time.perf_counter()
    while done < spec["batches"]:
        for views, _captions in loader:
            got = [list(v.shape) for v in views]
            assert got == shapes, f"views {got}, the spec says {shapes}"
            done += 1
            if done >= spec["batches"]:
                break
    seconds = time.perf_counter() - start
    items = done * spec["batch_size"]
    print(json.dumps({"items_per_s": items / seconds, "s_per_batch": seconds / done, "batches": done}))


if __name__ == "__main__":
    main()
