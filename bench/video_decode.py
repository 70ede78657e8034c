#!/usr/bin/env python3
"""Reference throughput: decode LeRobot videos with lerobot's own decoder.

Encodes FRAMES frames of SIZExSIZE with lerobot's encoder (`encode_video_frames`, its defaults: yuv420p,
a key frame every 2 frames, crf 30) as OUT_DIR/av1.mp4 (libsvtav1) and OUT_DIR/h264.mp4 (libx264), then
times `decode_video_frames` (the pyav backend, what `LeRobotDataset` uses without torchcodec) asking for
every frame's timestamp, in chunks of 10 consecutive frames (one `delta_timestamps`-style query each). Prints
one JSON line {"av1": frames/s, "h264": frames/s, "frames": N, "size": S, "backend": "pyav"}.

Usage: HF_HUB_OFFLINE=1 python bench/video_decode.py OUT_DIR [FRAMES] [SIZE]
"""
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from lerobot.datasets.video_utils import decode_video_frames, encode_video_frames  # noqa: E402

out = Path(sys.argv[1])
frames = int(sys.argv[2]) if len(sys.argv) > 2 else 300
size = int(sys.argv[3]) if len(sys.argv) > 3 else 224
fps = 30
out.mkdir(parents=True, exist_ok=True)
with tempfile.TemporaryDirectory() as tmp:
    y, x = np.mgrid[0:size, 0:size]
    for k in range(frames):
        img = np.stack([(x + 3 * k) % 256, (y + 2 * k) % 256, ((x + y) // 2 + k) % 256], axis=-1)
        s = size // 6
        x0 = (k * 2) % (size - s)
        img[size // 3 : size // 3 + s, x0 : x0 + s] = [250, 240, 30]
        Image.fromarray(img.astype(np.uint8)).save(f"{tmp}/frame-{k:06d}.png")
    for name, codec in [("av1", "libsvtav1"), ("h264", "h264")]:
        encode_video_frames(tmp, out / f"{name}.mp4", fps, vcodec=codec, overwrite=True)

result = {"frames": frames, "size": size, "backend": "pyav"}
for name in ["av1", "h264"]:
    ts = [k / fps for k in range(frames)]
    t0 = time.perf_counter()
    n = 0
    for i in range(0, frames, 10):
        n += len(decode_video_frames(out / f"{name}.mp4", ts[i : i + 10], 1e-4, "pyav"))
    result[name] = n / (time.perf_counter() - t0)
print(json.dumps(result))
