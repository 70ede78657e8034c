#!/usr/bin/env python3
"""Write tiny LeRobotDataset v3.0 fixtures whose cameras are stored as video, with lerobot's own writer.

Usage (from the repository root):
    HF_HUB_OFFLINE=1 /path/to/venv/bin/python scripts/lerobot/make_video_fixture.py [--force]

Writes, for each codec (AV1 with libsvtav1, lerobot's default; H.264 with libx264):
    crates/valuerl-data/tests/fixtures/lerobot_v30_<codec>/            the dataset
    crates/valuerl-data/tests/fixtures/lerobot_v30_<codec>.decoded/    lerobot's decode of every frame:
        <camera>.png, all frames of all episodes stacked vertically (frame k of the dataset at rows
        k*H .. (k+1)*H), decoded with lerobot.datasets.video_utils.decode_video_frames at each
        frame's timestamp, exactly as LeRobotDataset.__getitem__ asks for it
    crates/valuerl-data/tests/fixtures/lerobot_v30_<codec>.expected.json: episodes, lengths, success
        (from next.reward on the last frame), the decoder backend used.

Content (deterministic): 3 episodes of 6, 8 and 5 frames at 10 fps, two 64x64 cameras:
    front: a gradient whose colour shifts with the frame, and a bright 12x12 square moving right
    wrist: vertical bars whose phase moves with the frame, and a dark square moving down
    observation.state = [episode, frame], action = [frame / 10, -episode]
    next.reward = 1 on the last frame of episodes 0 and 2 (successes), 0 everywhere else;
    next.done = true on each last frame.
"""

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from lerobot.datasets.video_utils import decode_video_frames  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]
FIXTURES = REPO_ROOT / "crates/valuerl-data/tests/fixtures"
FPS = 10
H = W = 64
LENGTHS = [6, 8, 5]
SUCCESS = [True, False, True]
TASK = "insert the chip"
CAMERAS = ["front", "wrist"]
CODECS = {"av1": "libsvtav1", "h264": "h264"}


def front(ep, fr):
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([(2 * x + 20 * fr) % 256, (3 * y + 30 * ep) % 256, (x + y) % 256], axis=-1)
    x0 = 4 + 6 * fr
    img[20:32, x0 : x0 + 12] = [250, 240, 30]
    return img.astype(np.uint8)


def wrist(ep, fr):
    y, x = np.mgrid[0:H, 0:W]
    bars = ((x + 5 * fr) // 8) % 2
    img = np.stack([bars * 200 + 30, 60 + ep * 40 + 0 * y, 255 - bars * 180], axis=-1)
    y0 = 4 + 5 * fr
    img[y0 : y0 + 10, 40:50] = [10, 10, 10]
    return img.astype(np.uint8)


FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    **{
        f"observation.images.{c}": {
            "dtype": "video",
            "shape": (H, W, 3),
            "names": ["height", "width", "channels"],
        }
        for c in CAMERAS
    },
}


def write(out: Path, vcodec: str):
    ds = LeRobotDataset.create(
        repo_id="local/video-fixture",
        fps=FPS,
        features=FEATURES,
        root=out,
        robot_type="fixture",
        use_videos=True,
        vcodec=vcodec,
    )
    for ep, n in enumerate(LENGTHS):
        for fr in range(n):
            last = fr == n - 1
            ds.add_frame(
                {
                    "observation.state": np.array([ep, fr], dtype=np.float32),
                    "action": np.array([fr / 10, -ep], dtype=np.float32),
                    "next.reward": np.array([1.0 if last and SUCCESS[ep] else 0.0], dtype=np.float32),
                    "next.done": np.array([last]),
                    "observation.images.front": front(ep, fr),
                    "observation.images.wrist": wrist(ep, fr),
                    "task": TASK,
                }
            )
        ds.save_episode()
    ds.finalize()
    for leftover in ["images"]:
        if (out / leftover).exists():
            shutil.rmtree(out / leftover)


def decode_all(out: Path, decoded: Path):
    """lerobot's decode of every frame, as LeRobotDataset.__getitem__ asks for it."""
    ds = LeRobotDataset("local/video-fixture", root=out, video_backend="pyav")
    decoded.mkdir(parents=True)
    backend = ds.video_backend
    for cam in CAMERAS:
        key = f"observation.images.{cam}"
        strips = []
        for ep in range(len(LENGTHS)):
            meta = ds.meta.episodes[ep]
            from_ts = meta[f"videos/{key}/from_timestamp"]
            path = out / ds.meta.get_video_file_path(ep, key)
            ts = [from_ts + fr / FPS for fr in range(LENGTHS[ep])]
            frames = decode_video_frames(path, ts, ds.tolerance_s, backend)
            strips.append((frames.numpy() * 255).round().astype(np.uint8).transpose(0, 2, 3, 1))
            # __getitem__ gives the same frames.
            first = int(meta["dataset_from_index"])
            item = ds[first + LENGTHS[ep] - 1][key]
            assert np.array_equal(
                (item.numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0), strips[-1][-1]
            )
        Image.fromarray(np.concatenate([f for s in strips for f in s], axis=0)).save(decoded / f"{cam}.png")
    return backend


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--force", action="store_true", help="replace existing fixtures")
    args = ap.parse_args()
    for name, vcodec in CODECS.items():
        out = FIXTURES / f"lerobot_v30_{name}"
        decoded = FIXTURES / f"lerobot_v30_{name}.decoded"
        for p in [out, decoded]:
            if p.exists():
                if not args.force:
                    sys.exit(f"{p} exists; pass --force to overwrite")
                shutil.rmtree(p)
        write(out, vcodec)
        backend = decode_all(out, decoded)
        info = json.loads((out / "meta/info.json").read_text())
        expected = {
            "lerobot_version": lerobot.__version__,
            "vcodec": vcodec,
            "codec": {c: info["features"][f"observation.images.{c}"]["info"]["video.codec"] for c in CAMERAS},
            "decoder_backend": backend,
            "fps": FPS,
            "height": H,
            "width": W,
            "cameras": [f"observation.images.{c}" for c in CAMERAS],
            "lengths": LENGTHS,
            "success": SUCCESS,
        }
        (FIXTURES / f"lerobot_v30_{name}.expected.json").write_text(json.dumps(expected, indent=2) + "\n")
        print(f"wrote {out} ({vcodec}, decoded with {backend})")


if __name__ == "__main__":
    main()
