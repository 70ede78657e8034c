"""Success of several training recipes, one dot per seed with its 95% interval, one row per
recipe (docs/policy.md, issue 25).

Reads `valuerl eval --json` reports; plots with matplotlib.

    python scripts/analysis/recipe_seeds.py \
        --row "lr 2e-3=runs/a-s0.json,runs/a-s1.json,runs/a-s2.json" \
        --row "lr 1e-3=runs/b-s0.json,runs/b-s1.json" --title TITLE --out FIG.png
"""

import argparse

from seed_spread import seeds_of, summary, wilson


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--row", action="append", required=True, help="LABEL=EVAL.json,EVAL.json,...")
    ap.add_argument("--title", default="")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    rows = []
    for spec in a.row:
        label, files = spec.split("=", 1)
        seeds = seeds_of(files)
        rows.append((label, seeds))
        print(f"{label:40s} " + summary(seeds))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 0.55 * len(rows) + 1.2))
    for i, (label, seeds) in enumerate(rows):
        y = len(rows) - 1 - i
        k = len(seeds)
        for j, (p, n) in enumerate(seeds):
            lo, hi = wilson(p, n)
            dy = (j - (k - 1) / 2) * 0.12
            ax.plot([100 * lo, 100 * hi], [y + dy, y + dy], color="C0", lw=1, alpha=0.6)
            ax.plot(100 * p, y + dy, "o", color="C0", ms=4)
        mean = 100 * sum(p for p, _ in seeds) / k
        ax.plot(mean, y, "|", color="C3", ms=14, mew=2)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([r[0] for r in reversed(rows)])
    ax.set_xlim(0, 100)
    ax.set_xlabel("success (%), one dot per seed with its 95% interval; red: mean")
    ax.grid(axis="x", alpha=0.3)
    if a.title:
        ax.set_title(a.title, fontsize=10)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)


if __name__ == "__main__":
    main()
