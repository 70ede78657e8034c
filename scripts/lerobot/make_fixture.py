#!/usr/bin/env python3
"""Write a tiny LeRobotDataset v3.0 fixture with an image feature, using lerobot's own writer.

Usage (from the repository root):
    HF_HUB_OFFLINE=1 /path/to/venv/bin/python scripts/lerobot/make_fixture.py \
        [--out crates/valuerl-data/tests/fixtures/lerobot_v30_images] [--force]

Also writes <out>.expected.json: what a reader must find in the dataset (episodes, per-frame values,
sample pixels, parquet column types). Content is deterministic:
    state  = [episode, frame, 0.5]            (float32)
    action = [frame * 0.1, -1.0]              (float32)
    image  pixel (y, x) = ((10*y + x + 40*episode + 7*frame) % 256, 2*y, 3*x)   (uint8 RGB, 16x16)
Episode 0 has 3 frames with task "pick the cube", episode 1 has 4 frames with task "place the cube".
"""

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / "crates/valuerl-data/tests/fixtures/lerobot_v30_images"

FPS = 10
H = W = 16
EPISODES = [(3, "pick the cube"), (4, "place the cube")]
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
    "observation.images.cam": {
        "dtype": "image",
        "shape": (H, W, 3),  # lerobot compares shapes as tuples
        "names": ["height", "width", "channels"],
    },
}
# (episode, frame) pairs whose pixels are listed in expected.json, and the (y, x) sampled in each.
SAMPLE_FRAMES = [(0, 0), (0, 2), (1, 3)]
SAMPLE_PIXELS = [(0, 0), (0, 15), (15, 0), (15, 15), (5, 9)]


def state(ep, fr):
    return np.array([ep, fr, 0.5], dtype=np.float32)


def action(ep, fr):
    return np.array([fr * 0.1, -1.0], dtype=np.float32)


def image(ep, fr):
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([(10 * y + x + 40 * ep + 7 * fr) % 256, 2 * y, 3 * x], axis=-1)
    return img.astype(np.uint8)  # HWC


def arrow_types(path):
    schema = pq.read_schema(path)
    return {f.name: str(f.type) for f in schema}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--force", action="store_true", help="delete --out first if it exists")
    args = ap.parse_args()
    out: Path = args.out.resolve()
    if out.exists():
        if not args.force:
            sys.exit(f"{out} exists; pass --force to overwrite")
        shutil.rmtree(out)

    ds = LeRobotDataset.create(
        repo_id="local/fixture",
        fps=FPS,
        features=FEATURES,
        root=out,
        robot_type="fixture",
        use_videos=False,
    )
    for ep, (length, task) in enumerate(EPISODES):
        for fr in range(length):
            ds.add_frame(
                {
                    "observation.state": state(ep, fr),
                    "action": action(ep, fr),
                    "observation.images.cam": image(ep, fr),
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()

    # Leftover temporary image folder (lerobot deletes per-episode dirs, maybe not the parent).
    if (out / "images").exists() and not any((out / "images").rglob("*.png")):
        shutil.rmtree(out / "images")

    # ---- expected.json -------------------------------------------------------------------------
    episodes, frames, samples = [], [], []
    gidx = 0
    for ep, (length, task) in enumerate(EPISODES):
        episodes.append(
            {
                "episode_index": ep,
                "length": length,
                "tasks": [task],
                "dataset_from_index": gidx,
                "dataset_to_index": gidx + length,
            }
        )
        for fr in range(length):
            frames.append(
                {
                    "index": gidx,
                    "episode_index": ep,
                    "frame_index": fr,
                    "timestamp": float(np.float32(fr / FPS)),
                    "task_index": ep,
                    "task": task,
                    "observation.state": [float(v) for v in state(ep, fr)],
                    "action": [float(v) for v in action(ep, fr)],
                }
            )
            gidx += 1
    for ep, fr in SAMPLE_FRAMES:
        img = image(ep, fr)
        samples.append(
            {
                "episode_index": ep,
                "frame_index": fr,
                "index": sum(l for l, _ in EPISODES[:ep]) + fr,
                "pixels": [{"y": y, "x": x, "rgb": [int(c) for c in img[y, x]]} for (y, x) in SAMPLE_PIXELS],
            }
        )

    data_file = out / "data/chunk-000/file-000.parquet"
    pf = pq.ParquetFile(data_file)
    img_col = pq.read_table(data_file, columns=["observation.images.cam"]).column(0).to_pylist()
    first = img_col[0]
    is_png = isinstance(first, dict) and first.get("bytes", b"")[:8] == b"\x89PNG\r\n\x1a\n"

    expected = {
        "_comment": "Produced by scripts/lerobot/make_fixture.py with lerobot "
        + lerobot.__version__
        + ". Image pixel (y,x) of episode e, frame f = ((10*y + x + 40*e + 7*f) % 256, 2*y, 3*x).",
        "lerobot_version": lerobot.__version__,
        "codebase_version": "v3.0",
        "fps": FPS,
        "robot_type": "fixture",
        "total_episodes": len(EPISODES),
        "total_frames": gidx,
        "total_tasks": len(EPISODES),
        "tasks": [{"task_index": i, "task": t} for i, (_, t) in enumerate(EPISODES)],
        "image_key": "observation.images.cam",
        "image_shape_hwc": [H, W, 3],
        "image_storage": {
            "arrow_type": arrow_types(data_file)["observation.images.cam"],
            "bytes_are_png": bool(is_png),
            "path_of_first_frame": first.get("path") if isinstance(first, dict) else None,
        },
        "episodes": episodes,
        "frames": frames,
        "sample_pixels": samples,
        "data_parquet": {
            "path": "data/chunk-000/file-000.parquet",
            "num_rows": pf.metadata.num_rows,
            "num_row_groups": pf.metadata.num_row_groups,
            "columns": arrow_types(data_file),
        },
        "episodes_parquet": {
            "path": "meta/episodes/chunk-000/file-000.parquet",
            "columns": arrow_types(out / "meta/episodes/chunk-000/file-000.parquet"),
        },
        "tasks_parquet": {
            "path": "meta/tasks.parquet",
            "columns": arrow_types(out / "meta/tasks.parquet"),
        },
    }
    exp_path = out.parent / (out.name + ".expected.json")
    exp_path.write_text(json.dumps(expected, indent=2) + "\n")
    print(f"wrote {out} and {exp_path}")


if __name__ == "__main__":
    main()
