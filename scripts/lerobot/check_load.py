#!/usr/bin/env python3
"""Check that a LeRobotDataset v3.0 directory (e.g. one written by valuerl's Rust code) loads in lerobot.

Usage:
    HF_HUB_OFFLINE=1 python scripts/lerobot/check_load.py DATASET_DIR \
        [--expected FIXTURE.expected.json] [--require-column NAME ...] [--require-episode-column NAME ...] [--strict] \
        [--video-backend pyav|torchcodec] [--dump-frames OUT_DIR]

Loads DATASET_DIR with lerobot's own LeRobotDataset("local/x", root=DATASET_DIR) and checks:
  * metadata (fps, features, tasks, episodes, stats.json) loads and is self-consistent;
  * dataset[0] and dataset[len-1] load; every declared feature is present with its declared shape;
  * image/video features decode to float tensors of shape (3, H, W) in [0, 1];
  * the task of frame 0 is a real string (not the integer lerobot returns when tasks.parquet lacks pandas metadata);
  * every column of the data parquet files and of meta/episodes survives loading (extra columns included);
  * index / episode_index / frame_index / timestamp columns are consistent with meta/episodes and fps;
  * with --expected, the per-frame values and sample pixels match that JSON (see make_fixture.py).
With --dump-frames, lerobot's decode of every camera at the first, middle and last frame goes to
OUT_DIR/<camera key>/<episode>-<frame>.png (episode and frame index), for comparing decoders.
Exits 0 when all checks pass, 1 with a list of failures otherwise, 2 when the dataset cannot be loaded at all.
"""

import argparse
import json
import math
import os
import sys
import traceback
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
import torch  # noqa: E402

import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

DEFAULT_KEYS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
STAT_KEYS_REQUIRED = ("min", "max", "mean", "std", "count")
STAT_KEYS_QUANTILES = ("q01", "q10", "q50", "q90", "q99")

failures: list[str] = []
warnings: list[str] = []


def fail(msg: str) -> None:
    failures.append(msg)
    print(f"FAIL: {msg}")


def warn(msg: str) -> None:
    warnings.append(msg)
    print(f"WARN: {msg}")


def describe(v):
    if isinstance(v, torch.Tensor):
        return f"Tensor{tuple(v.shape)} {v.dtype}"
    if isinstance(v, np.ndarray):
        return f"ndarray{v.shape} {v.dtype}"
    return f"{type(v).__name__} {v!r}"[:120]


def image_hw(ft: dict) -> tuple[int, int]:
    """(H, W) of an image/video feature, using `names` to tell channel-last from channel-first."""
    shape, names = list(ft["shape"]), ft.get("names") or []
    if len(names) == 3 and names[0] in ("channels", "channel", "c"):
        return shape[1], shape[2]
    if len(names) == 3 and names[2] in ("channels", "channel", "c"):
        return shape[0], shape[1]
    # no usable names: guess from where the 3 is
    if shape[-1] == 3:
        return shape[0], shape[1]
    return shape[1], shape[2]


def check_item(ds: LeRobotDataset, idx: int) -> dict:
    print(f"\n--- dataset[{idx}] ---")
    try:
        item = ds[idx]
    except Exception as e:  # noqa: BLE001
        traceback.print_exc()
        fail(f"dataset[{idx}] raised {type(e).__name__}: {e}")
        return {}
    for k, v in item.items():
        print(f"  {k}: {describe(v)}")
    for key, ft in ds.features.items():
        if key not in item:
            fail(f"dataset[{idx}] lacks declared feature {key!r}")
            continue
        v = item[key]
        if ft["dtype"] in ("image", "video"):
            h, w = image_hw(ft)
            if not isinstance(v, torch.Tensor):
                fail(f"dataset[{idx}][{key!r}] is {type(v).__name__}, not a decoded tensor")
                continue
            if tuple(v.shape) != (3, h, w):
                fail(f"dataset[{idx}][{key!r}] has shape {tuple(v.shape)}, expected (3, {h}, {w})")
            if not v.is_floating_point():
                fail(f"dataset[{idx}][{key!r}] has dtype {v.dtype}, expected a float tensor")
            elif v.numel() and (v.min() < 0 or v.max() > 1):
                fail(f"dataset[{idx}][{key!r}] values outside [0, 1]: {float(v.min())}..{float(v.max())}")
        elif ft["dtype"] == "string":
            if not isinstance(v, str):
                fail(f"dataset[{idx}][{key!r}] should be a string, got {describe(v)}")
        else:
            if not isinstance(v, torch.Tensor):
                fail(f"dataset[{idx}][{key!r}] is {type(v).__name__}, expected a tensor")
                continue
            want = tuple(ft["shape"])
            got = tuple(v.shape)
            if not (got == want or (want == (1,) and got == ())):
                fail(f"dataset[{idx}][{key!r}] has shape {got}, declared {want}")
    task = item.get("task")
    if not isinstance(task, str):
        fail(
            f"dataset[{idx}]['task'] is {describe(task)}, not a string: meta/tasks.parquet must store the task "
            "string as the pandas index (column __index_level_0__ plus 'pandas' schema metadata)"
        )
    return item


def check_stats(ds: LeRobotDataset, strict: bool) -> None:
    print("\n--- meta/stats.json ---")
    stats_path = Path(ds.root) / "meta/stats.json"
    if not stats_path.exists():
        fail("meta/stats.json does not exist (policies need it for normalisation)")
        return
    stats = ds.meta.stats
    if stats is None:
        fail("dataset.meta.stats is None although meta/stats.json exists")
        return
    for key, ft in ds.features.items():
        if key not in stats:
            if key.startswith("observation.") or key == "action":
                fail(f"stats.json has no entry for feature {key!r} (policies normalise it)")
            elif strict and key not in DEFAULT_KEYS and ft["dtype"] != "string":
                fail(f"stats.json has no entry for feature {key!r}")
            else:
                warn(f"stats.json has no entry for {key!r}")
            continue
        st = stats[key]
        missing = [s for s in STAT_KEYS_REQUIRED if s not in st]
        if missing:
            fail(f"stats[{key!r}] lacks {missing}")
        missing_q = [s for s in STAT_KEYS_QUANTILES if s not in st]
        if missing_q:
            (fail if strict else warn)(f"stats[{key!r}] lacks quantiles {missing_q}")
        if ft["dtype"] in ("image", "video"):
            want = (3, 1, 1)
        else:
            want = tuple(ft["shape"])
        for s, v in st.items():
            arr = np.asarray(v)
            if s == "count":
                continue
            if arr.shape != want and not (want == (1,) and arr.shape == ()):
                fail(f"stats[{key!r}][{s!r}] has shape {arr.shape}, expected {want}")
            if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
                fail(f"stats[{key!r}][{s!r}] has non-finite values {arr.ravel()[:6]}")
        summary = {s: np.asarray(st[s]).ravel()[:4].round(4).tolist() for s in ("min", "max", "mean", "std") if s in st}
        print(f"  {key}: {summary}")


def parquet_columns(files: list[Path]) -> set[str]:
    cols: set[str] = set()
    for f in files:
        cols |= set(pq.read_schema(f).names)
    return cols


def check_columns_and_indices(ds: LeRobotDataset) -> None:
    print("\n--- columns, episodes and indices ---")
    root = Path(ds.root)
    data_files = sorted((root / "data").rglob("*.parquet"))
    ep_files = sorted((root / "meta/episodes").rglob("*.parquet"))
    if not data_files:
        fail("no parquet files under data/")
        return
    print(f"  data files: {[str(f.relative_to(root)) for f in data_files]}")
    data_cols = parquet_columns(data_files)
    hf_cols = set(ds.hf_dataset.column_names)
    print(f"  data parquet columns: {sorted(data_cols)}")
    lost = data_cols - hf_cols
    if lost:
        fail(f"data parquet columns lost when loading: {sorted(lost)}")
    undeclared = data_cols - set(ds.features)
    if undeclared:
        fail(f"data parquet columns not declared in info.json features: {sorted(undeclared)}")
    extra = sorted(data_cols - DEFAULT_KEYS - set(ds.meta.camera_keys) - {"observation.state", "action"})
    print(f"  extra (non-standard) data columns present after load: {extra}")

    ep_cols = parquet_columns(ep_files)
    ep_cols_nostats = {c for c in ep_cols if not c.startswith("stats/")}
    meta_ep_cols = set(ds.meta.episodes.column_names)
    print(f"  meta/episodes columns (without stats/*): {sorted(ep_cols_nostats)}")
    lost = ep_cols_nostats - meta_ep_cols
    if lost:
        fail(f"meta/episodes columns lost when loading: {sorted(lost)}")
    for need in ("episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index",
                 "data/chunk_index", "data/file_index"):
        if need not in meta_ep_cols:
            fail(f"meta/episodes lacks required column {need!r}")

    eps = ds.meta.episodes.with_format(None)
    n = len(eps)
    if n != ds.meta.total_episodes:
        fail(f"meta/episodes has {n} rows, info.json total_episodes = {ds.meta.total_episodes}")
    if ds.num_episodes != n:
        fail(f"dataset.num_episodes = {ds.num_episodes}, meta/episodes rows = {n}")
    task_names = [str(t) for t in ds.meta.tasks.index]
    expect_from = 0
    ep_index = eps["episode_index"] if "episode_index" in meta_ep_cols else []
    for i in range(n):
        row = eps[i]
        if row.get("episode_index") != i:
            fail(f"meta/episodes row {i} has episode_index {row.get('episode_index')}")
        a, b, length = row.get("dataset_from_index"), row.get("dataset_to_index"), row.get("length")
        if a != expect_from:
            fail(f"episode {i}: dataset_from_index {a}, expected {expect_from} (ranges must be contiguous)")
        if a is not None and b is not None and b - a != length:
            fail(f"episode {i}: dataset_to_index - dataset_from_index = {b - a} but length = {length}")
        expect_from = b if b is not None else expect_from
        tasks = row.get("tasks") or []
        if not tasks or not all(isinstance(t, str) for t in tasks):
            fail(f"episode {i}: tasks = {tasks!r}, expected a non-empty list of strings")
        for t in tasks:
            if t not in task_names:
                fail(f"episode {i}: task {t!r} is not in meta/tasks.parquet")
    if expect_from != ds.meta.total_frames:
        fail(f"episodes cover {expect_from} frames, info.json total_frames = {ds.meta.total_frames}")
    del ep_index

    # per-frame index columns, read straight from parquet (no image decoding)
    cols = ["index", "episode_index", "frame_index", "timestamp", "task_index"]
    tabs = [pq.read_table(f, columns=[c for c in cols if c in pq.read_schema(f).names]) for f in data_files]
    arr = {c: np.concatenate([t.column(c).to_numpy() for t in tabs]) for c in cols if c in tabs[0].column_names}
    missing = [c for c in cols if c not in arr]
    if missing:
        fail(f"data parquet lacks columns {missing}")
        return
    total = len(arr["index"])
    if total != ds.meta.total_frames:
        fail(f"data parquet has {total} rows, info.json total_frames = {ds.meta.total_frames}")
    if not np.array_equal(np.sort(arr["index"]), np.arange(total)):
        fail("column 'index' is not a permutation of 0..total_frames-1")
    for i in range(n):
        row = eps[i]
        sel = arr["episode_index"] == i
        fi = np.sort(arr["frame_index"][sel])
        if len(fi) != row["length"]:
            fail(f"episode {i}: {len(fi)} rows in data, length {row['length']} in meta/episodes")
        elif not np.array_equal(fi, np.arange(len(fi))):
            fail(f"episode {i}: frame_index is not 0..length-1")
        idx = np.sort(arr["index"][sel])
        if len(idx) and (idx[0] != row["dataset_from_index"] or idx[-1] != row["dataset_to_index"] - 1):
            fail(f"episode {i}: index range {idx[0]}..{idx[-1]} != [{row['dataset_from_index']}, "
                 f"{row['dataset_to_index']})")
    ts_err = np.abs(arr["timestamp"] - arr["frame_index"] / ds.fps)
    if ts_err.size and ts_err.max() > ds.tolerance_s:
        fail(f"timestamp != frame_index / fps (max error {ts_err.max():.3g} s > tolerance {ds.tolerance_s})")
    ti = arr["task_index"]
    if ti.size and (ti.min() < 0 or ti.max() >= len(task_names)):
        fail(f"task_index outside 0..{len(task_names) - 1}")


def check_expected(ds: LeRobotDataset, expected_path: Path) -> None:
    print(f"\n--- comparing with {expected_path} ---")
    exp = json.loads(expected_path.read_text())
    for k in ("fps", "total_episodes", "total_frames"):
        got = {"fps": ds.fps, "total_episodes": ds.meta.total_episodes, "total_frames": ds.meta.total_frames}[k]
        if got != exp[k]:
            fail(f"{k} = {got}, expected {exp[k]}")
    for ep in exp["episodes"]:
        row = ds.meta.episodes.with_format(None)[ep["episode_index"]]
        for k in ("length", "tasks", "dataset_from_index", "dataset_to_index"):
            if row.get(k) != ep[k]:
                fail(f"episode {ep['episode_index']}: {k} = {row.get(k)!r}, expected {ep[k]!r}")
    for fr in exp["frames"]:
        item = ds[fr["index"]]
        for k in ("episode_index", "frame_index", "task_index"):
            if int(item[k]) != fr[k]:
                fail(f"frame {fr['index']}: {k} = {int(item[k])}, expected {fr[k]}")
        if not math.isclose(float(item["timestamp"]), fr["timestamp"], abs_tol=1e-6):
            fail(f"frame {fr['index']}: timestamp = {float(item['timestamp'])}, expected {fr['timestamp']}")
        if item["task"] != fr["task"]:
            fail(f"frame {fr['index']}: task = {item['task']!r}, expected {fr['task']!r}")
        for k in ("observation.state", "action"):
            if not np.allclose(item[k].numpy(), np.asarray(fr[k], dtype=np.float32), atol=1e-6):
                fail(f"frame {fr['index']}: {k} = {item[k].tolist()}, expected {fr[k]}")
    key = exp.get("image_key")
    for s in exp.get("sample_pixels", []):
        img = ds[s["index"]][key]  # (3, H, W) float in [0, 1]
        for p in s["pixels"]:
            got = [int(round(float(c) * 255)) for c in img[:, p["y"], p["x"]]]
            if got != p["rgb"]:
                fail(f"frame {s['index']} pixel (y={p['y']}, x={p['x']}): rgb {got}, expected {p['rgb']}")
    print("  done")


def pre_load_checks(root: Path) -> None:
    """Checks that need only pyarrow and info.json, so their message is clear even when lerobot cannot load."""
    try:
        info = json.loads((root / "meta/info.json").read_text())
    except Exception as e:  # noqa: BLE001
        fail(f"meta/info.json is not valid JSON: {e}")
        return
    if info.get("codebase_version") != "v3.0":
        fail(f"info.json codebase_version is {info.get('codebase_version')!r}, lerobot 0.4 reads only 'v3.0'")
    features = set(info.get("features", {}))
    for sub in ("data", "meta/episodes"):
        files = sorted((root / sub).rglob("*.parquet"))
        if not files:
            fail(f"no parquet files under {sub}/")
    data_files = sorted((root / "data").rglob("*.parquet"))
    for f in data_files:
        try:
            names = set(pq.read_schema(f).names)
        except Exception as e:  # noqa: BLE001
            fail(f"{f.relative_to(root)} is not a readable parquet file: {e}")
            continue
        undeclared = names - features
        if undeclared:
            fail(f"{f.relative_to(root)} has columns not declared in info.json features: {sorted(undeclared)} "
                 "(lerobot refuses the dataset: declare them, e.g. {\"dtype\": \"float32\", \"shape\": [1], "
                 "\"names\": null})")
        absent = {k for k, ft in info.get("features", {}).items() if ft.get("dtype") != "video"} - names
        if absent:
            fail(f"{f.relative_to(root)} lacks declared (non-video) features: {sorted(absent)}")
    if not (root / "meta/tasks.parquet").exists():
        fail("meta/tasks.parquet does not exist")
    else:
        md = pq.read_schema(root / "meta/tasks.parquet").metadata or {}
        if b"pandas" not in md:
            fail("meta/tasks.parquet has no 'pandas' schema metadata: lerobot will read task indices instead of "
                 "task strings (store the string as column __index_level_0__ with pandas index metadata)")


def dump_frames(ds, out: Path) -> None:
    """lerobot's decode of each camera at the first, middle and last frame, as 8-bit PNG."""
    from PIL import Image

    for idx in sorted({0, len(ds) // 2, len(ds) - 1}):
        item = ds[idx]
        name = f"{int(item['episode_index'])}-{int(item['frame_index'])}.png"
        for key in ds.meta.camera_keys:
            chw = item[key].numpy()
            rgb = np.clip(np.rint(chw.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)
            (out / key).mkdir(parents=True, exist_ok=True)
            Image.fromarray(rgb).save(out / key / name)
    print(f"dumped frames to {out}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset_dir", type=Path)
    ap.add_argument("--expected", type=Path, help="an *.expected.json written by make_fixture.py")
    ap.add_argument("--require-column", action="append", default=[],
                    help="a data column that must survive loading and appear in dataset[i] (repeatable)")
    ap.add_argument("--require-episode-column", action="append", default=[],
                    help="a meta/episodes column that must survive loading (repeatable)")
    ap.add_argument("--strict", action="store_true", help="treat missing quantile stats as failures")
    ap.add_argument("--video-backend", help="lerobot's video decoder (pyav or torchcodec; lerobot's default if unset)")
    ap.add_argument("--dump-frames", type=Path, help="write decoded camera frames here as PNG")
    args = ap.parse_args()
    root = args.dataset_dir.resolve()
    print(f"lerobot {lerobot.__version__}, HF_HUB_OFFLINE={os.environ.get('HF_HUB_OFFLINE')}, dataset {root}")
    if not (root / "meta/info.json").exists():
        print(f"FAIL: {root}/meta/info.json does not exist")
        return 2
    pre_load_checks(root)
    try:
        kwargs = {"video_backend": args.video_backend} if args.video_backend else {}
        ds = LeRobotDataset("local/x", root=root, **kwargs)
    except Exception as e:  # noqa: BLE001
        traceback.print_exc()
        causes, c = [], e
        while c is not None:
            causes.append(f"{type(c).__name__}: {c}")
            c = c.__cause__ or c.__context__
        print(f"\nFAIL: lerobot could not load {root}:")
        for c in causes:
            print(f"  caused by {c}"[:2000])
        if failures:
            print("problems found before loading (likely the reason):")
            for f in failures:
                print(f"  - {f}")
        return 2

    print(f"num_episodes: {ds.num_episodes}")
    print(f"num_frames:   {ds.num_frames}  (len(dataset) = {len(ds)})")
    print(f"fps:          {ds.fps}")
    print(f"robot_type:   {ds.meta.robot_type}")
    print("features:")
    for k, ft in ds.features.items():
        print(f"  {k}: {json.dumps(ft)}")
    print(f"camera_keys: {ds.meta.camera_keys} (image: {ds.meta.image_keys}, video: {ds.meta.video_keys})")
    print(f"meta.tasks:\n{ds.meta.tasks}")

    if len(ds) != ds.meta.total_frames:
        fail(f"len(dataset) = {len(ds)}, info.json total_frames = {ds.meta.total_frames}")
    if len(ds.meta.tasks) != ds.meta.info.get("total_tasks"):
        fail(f"meta/tasks.parquet has {len(ds.meta.tasks)} rows, total_tasks = {ds.meta.info.get('total_tasks')}")
    if not all(isinstance(t, str) for t in ds.meta.tasks.index):
        fail(f"meta.tasks index is not strings: {list(ds.meta.tasks.index)[:5]} "
             "(tasks.parquet needs pandas metadata with the task string as __index_level_0__)")
    if "task_index" not in ds.meta.tasks.columns:
        fail(f"meta.tasks has no task_index column: {list(ds.meta.tasks.columns)}")
    elif list(ds.meta.tasks["task_index"]) != list(range(len(ds.meta.tasks))):
        fail(f"meta.tasks task_index is {list(ds.meta.tasks['task_index'])}, expected 0..n-1 in row order "
             "(lerobot looks tasks up by position: tasks.iloc[task_index])")

    if len(ds) == 0:
        fail("dataset is empty")
    else:
        first = check_item(ds, 0)
        last = check_item(ds, len(ds) - 1)
        for col in args.require_column:
            for name, it in (("dataset[0]", first), ("dataset[-1]", last)):
                if col not in it:
                    fail(f"required column {col!r} missing from {name}")
    check_columns_and_indices(ds)
    for col in args.require_episode_column:
        if col not in ds.meta.episodes.column_names:
            fail(f"required meta/episodes column {col!r} missing after load")
    check_stats(ds, args.strict)
    if args.dump_frames and len(ds) > 0:
        dump_frames(ds, args.dump_frames)
    if args.expected:
        check_expected(ds, args.expected)

    print()
    if warnings:
        print(f"{len(warnings)} warning(s)")
    if failures:
        print(f"FAILED: {len(failures)} check(s) failed for {root}:")
        for f in failures:
            print(f"  - {f}")
        return 1
    print(f"OK: {root} loads in lerobot {lerobot.__version__} and passes all checks")
    return 0


if __name__ == "__main__":
    sys.exit(main())
