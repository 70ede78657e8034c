#!/usr/bin/env python3
"""Load a progress sidecar written by `valuerl value export --format rabc` with lerobot's own RA-BC weighting.

Usage:
    HF_HUB_OFFLINE=1 .venv/bin/python scripts/lerobot/check_rabc.py DATASET/sarm_progress.parquet

Builds `lerobot.utils.rabc.RABCWeights(progress_path, chunk_size=2)` (what `lerobot-train --use_rabc=true`
builds), computes the weights of a batch of every frame's `index`, and prints `num_frames N` and the weight
statistics. Exit status 0 when the weights are finite and non-negative, 1 otherwise.
"""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402

from lerobot.utils.rabc import RABCWeights  # noqa: E402


def main():
    path = sys.argv[1]
    w = RABCWeights(progress_path=path, chunk_size=2, device=torch.device("cpu"))
    stats = w.get_stats()
    print("num_frames", stats["num_frames"])
    index = torch.tensor(pd.read_parquet(path)["index"].to_numpy())
    weights, batch_stats = w.compute_batch_weights({"index": index})
    weights = weights.numpy()
    print("weights", np.round(weights, 4).tolist())
    print("batch stats", batch_stats)
    ok = np.isfinite(weights).all() and (weights >= 0).all() and len(weights) == len(index)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
