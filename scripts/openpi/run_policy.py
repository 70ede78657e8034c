"""Run a policy served by `valuerl serve` in a simulated valuerl task through openpi-client:
the client-server loop a robot or a Python simulator uses.

    valuerl serve --policy runs/policy --port 8000 &
    python scripts/openpi/run_policy.py --port 8000 --episodes 10

Each episode: `{"reset": True}` to the server (a new history for the value estimator), reset
the environment to the layout of episode I of `valuerl eval --seed S`, then ask for a chunk,
execute its first `n_action_steps` actions (from the server's metadata), and repeat until
the task succeeds or times out. Prints one line per episode and the success rate; `--json`
writes them, with round-trip times.
"""

import argparse
import json
import time

import numpy as np
from openpi_client import websocket_client_policy

from valuerl_env import ValuerlEnv


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--valuerl", default="valuerl", help="the valuerl binary")
    ap.add_argument("--task", default="chip-insertion")
    ap.add_argument("--seed", type=int, default=0, help="layouts of `valuerl eval --seed`")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args()

    client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port, api_key=args.api_key)
    meta = client.get_server_metadata()
    keys = [k for k, v in meta["observation"].items() if not v.get("optional")]
    horizon = meta["action"]["shape"][0]
    n_steps = int(meta.get("n_action_steps", horizon))
    needs_images = any(k.startswith("observation.images.") for k in keys)
    env = ValuerlEnv(args.valuerl, args.task, args.seed, render=needs_images)
    episodes, round_trips = [], []
    try:
        for ep in range(args.episodes):
            client.infer({"reset": True})
            obs, info = env.reset(ep)
            steps, done, success, values = 0, False, False, []
            while not done and steps < env.spec["max_steps"]:
                t0 = time.perf_counter()
                reply = client.infer({k: obs[k] for k in keys})
                round_trips.append((time.perf_counter() - t0) * 1e3)
                if "value" in reply:
                    values.append(float(reply["value"]))
                for action in np.asarray(reply["actions"])[:n_steps]:
                    obs, _reward, terminated, truncated, info = env.step(action)
                    steps += 1
                    if terminated or truncated:
                        success, done = bool(terminated), True
                        break
            episodes.append({"episode": ep, "success": success, "steps": steps,
                             "final_stage": info.get("stage_name"), "values": values})
            print(f"episode {ep}: {'success' if success else 'failure'} after {steps} steps "
                  f"({info.get('stage_name')})", flush=True)
    finally:
        env.close()
    rate = sum(e["success"] for e in episodes) / max(len(episodes), 1)
    rt = np.asarray(round_trips)
    print(f"success {rate:.1%} over {len(episodes)} episodes; round trip median {np.median(rt):.2f} ms, "
          f"p99 {np.percentile(rt, 99):.2f} ms ({len(rt)} requests)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"success_rate": rate, "episodes": episodes,
                       "round_trip_ms": {"median": float(np.median(rt)), "p99": float(np.percentile(rt, 99))},
                       "metadata": {k: v for k, v in meta.items() if k != "observation"}}, f, indent=1)


if __name__ == "__main__":
    main()
