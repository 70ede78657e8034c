"""Success of one training recipe over many seeds, beside ensembles of those seeds
(docs/policy.md, issue 25).

Reads `valuerl eval --json` reports; plots with matplotlib.

    python scripts/analysis/seed_spread.py --seed 0=evals/base-s0.json ... \
        --ensemble "0+2=evals/ens02.json" ... --out FIG.png
"""

import argparse
import json
import math

import numpy as np


def rate(path):
    r = json.load(open(path))
    return r["success_rate"], r["episodes"]


def seeds_of(files):
    """(rate, episodes) of each report in a comma-separated list of paths."""
    return [rate(f) for f in files.split(",") if f]


def summary(seeds):
    """The seeds' rates in percent, their mean and spread, on one line."""
    rates = [100 * p for p, _ in seeds]
    return (
        " / ".join(f"{r:.1f}" for r in rates)
        + f"  mean {sum(rates) / len(rates):.1f}  spread {max(rates) - min(rates):.1f}"
    )


def wilson(p, n, z=1.96):
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", action="append", default=[], help="NAME=EVAL.json (repeat)")
    ap.add_argument("--ensemble", action="append", default=[], help="NAME=EVAL.json (repeat)")
    ap.add_argument("--title", default="BC, tiny recipe, 400 episodes of the default mix")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    rows = [("seed " + s.split("=", 1)[0], *rate(s.split("=", 1)[1]), "C0") for s in a.seed]
    rows += [("mean of " + s.split("=", 1)[0], *rate(s.split("=", 1)[1]), "C3") for s in a.ensemble]
    for name, p, n, _ in rows:
        lo, hi = wilson(p, n)
        print(f"{name:24s} {100 * p:5.1f}%  [{100 * lo:.1f}, {100 * hi:.1f}]  ({n} episodes)")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.8))
    x = np.arange(len(rows))
    p = np.array([r[1] for r in rows])
    ci = np.array([wilson(r[1], r[2]) for r in rows])
    ax.bar(x, 100 * p, color=[r[3] for r in rows])
    ax.errorbar(x, 100 * p, yerr=[100 * (p - ci[:, 0]), 100 * (ci[:, 1] - p)], fmt="none", ecolor="k", capsize=3)
    ax.set_xticks(x, [r[0] for r in rows], rotation=40, ha="right", fontsize=8)
    ax.set_ylabel("success (%), 95% Wilson interval")
    ax.set_title(a.title + ": single seeds (blue), chunk-averaged ensembles (red)", fontsize=9)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
