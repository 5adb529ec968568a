#!/usr/bin/env python3
"""Draw a run's logged segmentation score (log.segscore_every_steps) as a PNG.

Reads the run's TensorBoard event files (RUN/tb: `segscore/kitchen` with its
95% bootstrap interval `segscore/kitchen_low` / `_high`, and
`segscore/best_single_head`) with TensorBoard's own reader and plots them
against the step, in the paper's unit (Jaccard x 100). TensorBoard and Pillow
only (the bootstrap's venv has both):

    .deps/venv/bin/python scripts/plot_segscore.py checkpoints/demo_dino --out segscore_curve.png
"""
import argparse
import pathlib
import sys

from PIL import Image, ImageDraw, ImageFont
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

TAGS = ["segscore/kitchen", "segscore/kitchen_low", "segscore/kitchen_high", "segscore/best_single_head"]


def points(tb):
    ea = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    ea.Reload()
    if not set(TAGS) <= set(ea.Tags()["scalars"]):
        return []
    series = [{e.step: 100 * e.value for e in ea.Scalars(t)} for t in TAGS]
    return [(step, *(s[step] for s in series)) for step in sorted(series[0])]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args()
    tb = args.run / "tb"
    rows = points(tb) if tb.is_dir() else []
    if not rows:
        sys.exit(f"{tb}: no segscore/kitchen values (was the run trained with log.segscore_every_steps > 0?)")
    w, h, left, right, top, bottom = 720, 420, 60, 20, 40, 50
    xmax = max(r[0] for r in rows) or 1
    ymax = max(max(r[3], r[4]) for r in rows) * 1.1 or 1
    x = lambda s: left + (w - left - right) * s / xmax
    y = lambda v: h - bottom - (h - top - bottom) * v / ymax
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    d.line([(left, top), (left, h - bottom), (w - right, h - bottom)], fill="black")
    for i in range(6):
        v, s = ymax * i / 5, xmax * i / 5
        d.text((5, y(v) - 6), f"{v:.1f}", fill="black", font=font)
        d.text((x(s) - 10, h - bottom + 6), f"{s:.0f}", fill="black", font=font)
    band = [(x(r[0]), y(r[3])) for r in rows] + [(x(r[0]), y(r[2])) for r in reversed(rows)]
    if len(rows) > 1:
        d.polygon(band, fill=(200, 215, 240))
    d.line([(x(r[0]), y(r[1])) for r in rows], fill=(30, 70, 160), width=2)
    d.line([(x(r[0]), y(r[4])) for r in rows], fill=(200, 90, 30), width=1)
    for r in rows:
        d.ellipse([x(r[0]) - 3, y(r[1]) - 3, x(r[0]) + 3, y(r[1]) + 3], fill=(30, 70, 160))
    d.text((left, 10), f"{args.run.name}: kitchen segmentation score (Jaccard x 100) by step; band: 95% bootstrap over frames",
           fill="black", font=font)
    d.text((left + 10, top + 4), "blue: best head per object; orange: best single head", fill="black", font=font)
    d.text((w // 2 - 15, h - 20), "step", fill="black", font=font)
    img.save(args.out)
    print(f"{args.out}: {len(rows)} measurements, last {rows[-1][1]:.1f} [{rows[-1][2]:.1f}, {rows[-1][3]:.1f}] at step {rows[-1][0]}")


if __name__ == "__main__":
    main()
