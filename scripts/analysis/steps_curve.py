"""Success against training steps, one curve per policy: a dot per seed with its 95% interval
and a line through the means (docs/policy.md, issue 25).

Reads `valuerl eval --json` reports; plots with matplotlib.

    python scripts/analysis/steps_curve.py \
        --curve "BC=20000:runs/bc-s0.json,runs/bc-s1.json;30000:runs/bc30-s0.json" \
        --curve "VG-Strict=20000:runs/vg-s0.json;40000:runs/vg40-s0.json" --out FIG.png
"""

import argparse

from seed_spread import seeds_of, summary, wilson


def parse(spec):
    label, points = spec.split("=", 1)
    curve = []
    for point in points.split(";"):
        steps, files = point.split(":", 1)
        curve.append((int(steps), seeds_of(files)))
    return label, sorted(curve)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--curve", action="append", required=True, help="LABEL=STEPS:EVAL.json,...;...")
    ap.add_argument("--title", default="")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    curves = [parse(c) for c in a.curve]
    for label, curve in curves:
        for steps, seeds in curve:
            print(f"{label:12s} {steps:6d} steps: " + summary(seeds))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for c, (label, curve) in enumerate(curves):
        color = f"C{c}"
        xs, means = [], []
        for steps, seeds in curve:
            k = len(seeds)
            for j, (p, n) in enumerate(seeds):
                lo, hi = wilson(p, n)
                x = steps + (j - (k - 1) / 2) * 500 + (c - 0.5) * 300
                ax.plot([x, x], [100 * lo, 100 * hi], color=color, lw=1, alpha=0.4)
                ax.plot(x, 100 * p, "o", color=color, ms=3.5)
            xs.append(steps)
            means.append(100 * sum(p for p, _ in seeds) / k)
        ax.plot(xs, means, "-", color=color, lw=2, label=f"{label} (mean of the seeds)")
    ax.set_ylim(0, 100)
    ax.set_xlabel("training steps (one run per seed and step count)")
    ax.set_ylabel("success (%), one dot per seed with its 95% interval")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=9)
    if a.title:
        ax.set_title(a.title, fontsize=10)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)


if __name__ == "__main__":
    main()
