"""Writes an H.264 MP4 with B-frames (as camera and Ego4D videos have; egossl's
own writer makes none): 240 frames at 30 fps, 128 x 32, each frame's index in
8 black/white squares (the code tests/data.rs reads back). Arguments: the
output path, the B-frame count, the keyframe interval.
"""
import sys

import av
import numpy as np

path, bframes, gop = sys.argv[1], sys.argv[2], sys.argv[3]
with av.open(path, "w") as container:
    stream = container.add_stream("libx264", rate=30)
    stream.width, stream.height, stream.pix_fmt = 128, 32, "yuv420p"
    stream.options = {"bf": bframes, "g": gop, "preset": "medium"}
    for i in range(240):
        image = np.full((32, 128, 3), 5, np.uint8)
        for bit in range(8):
            if (i >> bit) & 1:
                image[:16, bit * 16:(bit + 1) * 16] = 250
        for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
