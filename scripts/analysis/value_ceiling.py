"""How much within-stage progress the low-dimensional observation carries (issue 18).

Fits a gradient-boosted regressor (scikit-learn's HistGradientBoostingRegressor, one thread)
of the value target of appendix A, v* = clip(1 - r*/T_max, 0, 1) with r* = T - t (+ C_fail
on a failed episode), on `observation.state` and `observation.environment_state` of the
training episodes, and scores its predictions on the held-out episodes with MOR and stage
VOC exactly as valuerl-metrics defines them (`progress::mor`, `progress::stage_voc`: stages
of at least 5 frames, constant stages skipped, stage VOC over successful episodes only). It
is a reference for the value estimator, not a valuerl feature: a regressor with no images,
no history and no network shows what a good estimate of E[v* | observation] reaches on the
same data.

    python scripts/analysis/value_ceiling.py --train D400 --heldout H100 [--t-max 1000 --c-fail 500]

Needs numpy, pyarrow, scipy, scikit-learn.
"""

import argparse
import glob
from collections import defaultdict

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.stats import spearmanr
from sklearn.ensemble import HistGradientBoostingRegressor

MIN_STAGE_FRAMES = 5  # valuerl_metrics::progress::STAGE_VOC_MIN_FRAMES


def load(root, t_max, c_fail):
    cols = ["observation.state", "observation.environment_state", "episode_index", "frame_index"]
    files = sorted(glob.glob(f"{root}/data/chunk-*/*.parquet"))
    t = pa.concat_tables([pq.read_table(f, columns=cols) for f in files])
    x = np.hstack([np.stack(t[c].to_numpy(zero_copy_only=False)) for c in cols[:2]])
    ep, fr = t["episode_index"].to_numpy(), t["frame_index"].to_numpy()
    rows = pa.concat_tables(
        [pq.read_table(f) for f in sorted(glob.glob(f"{root}/meta/episodes/chunk-*/*.parquet"))]
    ).to_pylist()
    meta = {r["episode_index"]: r for r in rows}
    y = np.empty(len(ep))
    for i, m in meta.items():
        idx = np.where(ep == i)[0]
        r = (len(idx) - fr[idx]) + (0.0 if m["valuerl/success"] else c_fail)
        y[idx] = np.clip(1.0 - r / t_max, 0.0, 1.0)
    return x, y, ep, fr, meta


def intervals(boundaries, n):
    b = list(boundaries)
    if b and b[-1] < n:
        b.append(n)
    return list(zip(b[:-1], b[1:]))


def score(v, ep, meta):
    """Mean MOR over episodes with two or more stages, mean stage VOC over successful ones,
    and stage VOC by stage name and by operator."""
    mors, svoc = [], []
    by_stage, by_op = defaultdict(list), defaultdict(list)
    for i, m in meta.items():
        vals = v[np.where(ep == i)[0]]
        iv = intervals(m["valuerl/subgoal_boundaries"], len(vals))
        mid = [vals[(s + e) // 2] for s, e in iv]
        if len(mid) >= 2:
            mors.append(np.mean([b > a for a, b in zip(mid, mid[1:])]))
        if not m["valuerl/success"]:
            continue
        per = []
        for j, (s, e) in enumerate(iv):
            if e - s >= MIN_STAGE_FRAMES and np.ptp(vals[s:e]) > 0:
                r = spearmanr(np.arange(e - s), vals[s:e]).correlation
                per.append(r)
                names = m["valuerl/stage_names"]
                by_stage[names[j] if j < len(names) else str(j)].append(r)
                by_op[m["valuerl/operator"]].append(r)
        if per:
            svoc.append(np.mean(per))
    return np.mean(mors), np.mean(svoc), by_stage, by_op


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", required=True, help="LeRobot dataset the regressor is fitted on")
    ap.add_argument("--heldout", required=True, help="LeRobot dataset it is scored on")
    ap.add_argument("--t-max", type=float, default=1000.0)
    ap.add_argument("--c-fail", type=float, default=500.0)
    a = ap.parse_args()
    x, y, ep, fr, meta = load(a.train, a.t_max, a.c_fail)
    xh, yh, eph, frh, metah = load(a.heldout, a.t_max, a.c_fail)
    mor, svoc, _, _ = score(yh, eph, metah)
    print(f"the target itself on {a.heldout}: MOR {mor:.3f}, stage VOC {svoc:.3f}")
    for name, f, fh in [
        ("observation", x, xh),
        ("observation + frame index", np.hstack([x, fr[:, None]]), np.hstack([xh, frh[:, None]])),
    ]:
        reg = HistGradientBoostingRegressor(
            max_iter=400, learning_rate=0.1, max_leaf_nodes=63, random_state=0
        ).fit(f, y)
        mor_in, svoc_in, _, _ = score(reg.predict(f), ep, meta)
        p = reg.predict(fh)
        mor, svoc, by_stage, by_op = score(p, eph, metah)
        print(
            f"{name}: held out MOR {mor:.3f}, stage VOC {svoc:.3f}, mean abs error "
            f"{np.abs(p - yh).mean():.4f}; on its own training episodes MOR {mor_in:.3f}, "
            f"stage VOC {svoc_in:.3f}"
        )
        for k, v in by_stage.items():
            print(f"  stage {k:<16} {np.mean(v):+.2f} ({len(v)} stages)")
        for k, v in by_op.items():
            print(f"  operator {k:<13} {np.mean(v):+.2f} ({len(v)} stages)")


if __name__ == "__main__":
    main()
