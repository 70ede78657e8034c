#!/usr/bin/env python3
"""Reference throughput: write a LeRobotDataset v3.0 with lerobot's own writer.

The same shape of data as `valuerl bench` writes: EPISODES episodes of FRAMES frames, three
64x64 RGB image features, a 6-d state and a 6-d action, images stored as PNG in parquet
(use_videos=False). Prints one JSON line {"frames": N, "seconds": S, "frames_per_s": R}.

Usage: HF_HUB_OFFLINE=1 python bench/lerobot_write.py OUT_DIR [EPISODES] [FRAMES]
"""
import json
import os
import shutil
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

out = sys.argv[1]
episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 10
frames = int(sys.argv[3]) if len(sys.argv) > 3 else 200
size = 64
if os.path.exists(out):
    shutil.rmtree(out)
features = {
    "observation.state": {"dtype": "float32", "shape": (6,), "names": None},
    "action": {"dtype": "float32", "shape": (6,), "names": None},
}
for cam in ["scene", "wrist", "closeup"]:
    features[f"observation.images.{cam}"] = {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
rng = np.random.default_rng(0)
# Blocky images like the simulator's (flat-shaded boxes compress like this, noise would not).
base = np.zeros((size, size, 3), dtype=np.uint8)
base[:, :] = (52, 58, 70)
base[size // 2 :, :] = (150, 140, 125)
t0 = time.perf_counter()
ds = LeRobotDataset.create(repo_id="local/bench", fps=10, root=out, features=features, use_videos=False, robot_type="bench")
for e in range(episodes):
    for t in range(frames):
        img = base.copy()
        x = (t * 3 + e * 7) % (size - 12)
        img[20:32, x : x + 12] = (210, 175, 40)
        frame = {
            "observation.state": rng.standard_normal(6).astype(np.float32),
            "action": rng.standard_normal(6).astype(np.float32),
            "task": "Insert the chip into the slot of the PCB.",
        }
        for cam in ["scene", "wrist", "closeup"]:
            frame[f"observation.images.{cam}"] = img
        ds.add_frame(frame)
    ds.save_episode()
ds.finalize()
secs = time.perf_counter() - t0
n = episodes * frames
print(json.dumps({"frames": n, "seconds": secs, "frames_per_s": n / secs}))
