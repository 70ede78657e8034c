"""Chip insertion's "adjust PCB pose" stage: what the demonstrations command near the fixture,
and where a policy's rollouts stop (docs/policy.md, issue 25).

Reads LeRobot datasets written by valuerl (`dataset generate`, or `eval --record K`, whose
rollouts land in `<out>.rollouts/dataset`) with pyarrow; plots with matplotlib.

    python scripts/analysis/adjust_stage.py --demos DATA [--rollouts DIR ...] --out FIG.png

Prints, for the demonstration frames with the PCB held over the fixture (within 15 mm of its
goal, not yet mounted), the mean and median lateral command towards the goal, the share of
paused frames and the share of frames moving down / up, by lateral error and height; and for
each rollout that ends in the stage, its state and commands over its last 150 steps.
"""

import argparse
import glob

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# observation.environment_state of chip-insertion (valuerl_sim::chip::ENV_STATE_NAMES).
PCB_Z, PCB_YAW, PCB_HELD, PCB_MOUNTED, PCB_FIX_X, PCB_FIX_Y = 2, 3, 4, 5, 22, 23
# Height of the PCB's underside above the fixture's top: pcb_z - PCB half thickness - top.
PCB_BOTTOM_OVER_FIXTURE = 1.5 + 20.0


def frames(root):
    files = sorted(glob.glob(f"{root}/data/*/*.parquet"))
    if not files:
        raise SystemExit(f"{root}: no data/*/*.parquet")
    cols = ["episode_index", "observation.environment_state", "action"]
    t = pa.concat_tables([pq.read_table(f, columns=cols) for f in files])
    env = np.array(t.column("observation.environment_state").to_pylist(), dtype=np.float32)
    act = np.array(t.column("action").to_pylist(), dtype=np.float32)
    ep = np.array(t.column("episode_index").to_pylist())
    return ep, env, act


def adjust_stage(env):
    """Mask of frames in the stage near the fixture, lateral error (mm), height (mm)."""
    err = np.hypot(env[:, PCB_FIX_X], env[:, PCB_FIX_Y])
    height = env[:, PCB_Z] - PCB_BOTTOM_OVER_FIXTURE
    held = (env[:, PCB_HELD] > 0.5) & (env[:, PCB_MOUNTED] < 0.5)
    return held & (err < 15.0), err, height


def towards_goal(env, act, err):
    """The lateral command's component towards the goal (mm per step)."""
    ex, ey = env[:, PCB_FIX_X], env[:, PCB_FIX_Y]
    return -(ex * act[:, 0] + ey * act[:, 1]) / np.maximum(err, 1e-6)


ERR_BANDS = [(0, 1), (1, 2), (2, 3), (3, 5), (5, 8), (8, 15)]
HEIGHT_BANDS = [(0, 15), (15, 45), (45, 80)]


def demo_table(env, act):
    near, err, height = adjust_stage(env)
    lateral = towards_goal(env, act, err)
    paused = np.abs(act[:, :5]).sum(axis=1) < 1e-6
    rows = []
    print("demonstrations, PCB held over the fixture:")
    print("error mm  height mm  frames  lateral mean  median  paused  down  up")
    for lo, hi in ERR_BANDS:
        for hlo, hhi in HEIGHT_BANDS:
            m = near & (err >= lo) & (err < hi) & (height >= hlo) & (height < hhi)
            if m.sum() < 20:
                continue
            row = (lo, hi, hlo, hhi, int(m.sum()), lateral[m].mean(), np.median(lateral[m]),
                   paused[m].mean(), (act[m, 2] < -0.3).mean(), (act[m, 2] > 0.3).mean())
            rows.append(row)
            print("%4g-%-4g  %3g-%-5g  %6d  %+12.2f  %+6.2f  %6.2f  %4.2f  %4.2f" % row)
    return rows


def stuck(ep, env, act, name):
    """(height, error) over the last 150 steps of each rollout that ends in the stage."""
    out = []
    for e in sorted(set(ep.tolist())):
        m = ep == e
        E, A = env[m], act[m]
        near, err, height = adjust_stage(E)
        held = (E[:, PCB_HELD] > 0.5) & (E[:, PCB_MOUNTED] < 0.5)
        if not held[-1]:
            continue
        last = np.where(held)[0][-150:]
        lateral = towards_goal(E, A, err)[last]
        print(
            f"{name} episode {e}: error {err[last].mean():.1f} mm, yaw {E[last, PCB_YAW].mean():+.1f} deg, "
            f"{height[last].mean():.1f} mm above the fixture; commands: lateral {lateral.mean():+.2f}, "
            f"dz {A[last, 2].mean():+.2f} mm per step"
        )
        out.append((height[last].mean(), err[last].mean()))
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demos", required=True, help="demonstration dataset")
    p.add_argument("--rollouts", action="append", default=[], help="rollout dataset (repeat)")
    p.add_argument("--out", help="figure (png)")
    a = p.parse_args()
    _, env, act = frames(a.demos)
    rows = demo_table(env, act)
    stops = {}
    for r in a.rollouts:
        ep, env_r, act_r = frames(r)
        stops[r] = stuck(ep, env_r, act_r, r)
    if not a.out:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for hlo, hhi in HEIGHT_BANDS:
        pts = [(0.5 * (r[0] + r[1]), r[5]) for r in rows if r[2] == hlo]
        if pts:
            x, y = zip(*pts)
            ax1.plot(x, y, "o-", label=f"{hlo}-{hhi} mm above the fixture")
    ax1.axhline(0, color="k", lw=0.5)
    ax1.set_xlabel("PCB's lateral error (mm)")
    ax1.set_ylabel("mean lateral command towards the goal (mm/step)")
    ax1.set_title("Demonstrations: lateral correction by height")
    ax1.legend(fontsize=8)
    for r, pts in stops.items():
        if pts:
            h, e = zip(*pts)
            ax2.scatter(e, h, s=18, label=r.rstrip("/").removesuffix("/dataset").split("/")[-1])
    ax2.axhspan(0, 45, color="0.9", zorder=-1)
    ax2.set_xlabel("lateral error (mm), mean of the last 150 steps")
    ax2.set_ylabel("height above the fixture (mm)")
    ax2.set_title("Rollouts stopped in the stage")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
