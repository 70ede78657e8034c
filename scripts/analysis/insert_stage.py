"""Chip insertion's last stages: where a policy's rollouts end when the chip is not seated,
and one rollout's approach to the slot step by step (docs/policy.md, issue 25).

Reads LeRobot datasets written by valuerl (`eval --record K` puts its rollouts in
`<out>.rollouts/dataset`) with pyarrow.

    python scripts/analysis/insert_stage.py --rollouts DIR [--rollouts DIR ...] [--trace EPISODE]

For every rollout whose chip is not seated at the end it prints, over its last 150 steps,
whether the chip is held, the chip's lateral distance from the slot, the height of the chip's
bottom above the rim, and the mean commands; then a summary of the rollouts that end holding
the chip at rim height (pressed on the rim). `--trace E` prints episode E of the first
dataset frame by frame from 5 steps before the chip is grasped.
"""

import argparse
import glob

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# observation.environment_state of chip-insertion (valuerl_sim::chip::ENV_STATE_NAMES).
PCB_MOUNTED, CHIP_TILT, CHIP_HELD, CHIP_SEATED = 5, 9, 10, 11
CHIP_TO_SLOT_X, CHIP_TO_SLOT_Y, CHIP_ABOVE_RIM = 24, 25, 26
TAIL = 150


def frames(root):
    files = sorted(glob.glob(f"{root}/data/*/*.parquet"))
    if not files:
        raise SystemExit(f"{root}: no data/*/*.parquet")
    cols = ["episode_index", "observation.environment_state", "action", "subgoal_index"]
    t = pa.concat_tables([pq.read_table(f, columns=cols) for f in files])
    ep = np.array(t.column("episode_index").to_pylist())
    env = np.array(t.column("observation.environment_state").to_pylist(), dtype=np.float32)
    act = np.array(t.column("action").to_pylist(), dtype=np.float32)
    stage = np.array(t.column("subgoal_index").to_pylist())
    return ep, env, act, stage


def lateral(env):
    return np.hypot(env[:, CHIP_TO_SLOT_X], env[:, CHIP_TO_SLOT_Y])


def ends(root):
    ep, env, act, stage = frames(root)
    pressed = []
    print(f"== {root}")
    for e in np.unique(ep):
        m = ep == e
        s, a = env[m][-TAIL:], act[m][-TAIL:]
        if s[-1, CHIP_SEATED] > 0.5:
            continue
        lat = lateral(s)
        row = (
            f"episode {e:3d}: stage {stage[m][-1]}, chip held {s[-1, CHIP_HELD]:.0f}, "
            f"PCB mounted {s[-1, PCB_MOUNTED]:.0f}, {lat.mean():6.2f} mm from the slot, "
            f"{s[:, CHIP_ABOVE_RIM].mean():6.1f} mm above the rim; commands: lateral "
            f"{np.hypot(a[:, 0], a[:, 1]).mean():.3f}, dz {a[:, 2].mean():+.3f} mm per step, "
            f"gripper {a[:, 5].mean():.2f}"
        )
        print(row)
        on_rim = s[-1, CHIP_HELD] > 0.5 and abs(s[:, CHIP_ABOVE_RIM].mean()) < 0.05
        if on_rim:
            pressed.append((lat.mean(), a[:, 2].mean(), np.hypot(a[:, 0], a[:, 1]).mean()))
    n = len(np.unique(ep))
    if pressed:
        p = np.array(pressed)
        print(
            f"{len(pressed)} of {n} rollouts end pressing the held chip on the rim: "
            f"{p[:, 0].min():.1f}-{p[:, 0].max():.1f} mm from the slot, dz "
            f"{p[:, 1].min():+.2f} to {p[:, 1].max():+.2f}, lateral "
            f"{p[:, 2].min():.2f}-{p[:, 2].max():.2f} mm per step"
        )
    else:
        print(f"none of {n} rollouts ends pressing the held chip on the rim")


def trace(root, episode):
    ep, env, act, stage = frames(root)
    m = ep == episode
    s, a, g = env[m], act[m], stage[m]
    start = max(int(np.argmax(s[:, CHIP_HELD] > 0.5)) - 5, 0)
    lat = lateral(s)
    for t in range(start, len(s)):
        print(
            f"{t:4d} stage {g[t]} lateral {lat[t]:6.2f} mm (x {s[t, CHIP_TO_SLOT_X]:+6.2f}, "
            f"y {s[t, CHIP_TO_SLOT_Y]:+6.2f}) above rim {s[t, CHIP_ABOVE_RIM]:6.1f} mm, tilt "
            f"{s[t, CHIP_TILT]:+5.2f} | command {a[t, 0]:+5.2f} {a[t, 1]:+5.2f} {a[t, 2]:+5.2f} "
            f"mm, gripper {a[t, 5]:.1f}"
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rollouts", action="append", required=True)
    ap.add_argument("--trace", type=int)
    args = ap.parse_args()
    for r in args.rollouts:
        ends(r)
    if args.trace is not None:
        trace(args.rollouts[0], args.trace)


if __name__ == "__main__":
    main()
