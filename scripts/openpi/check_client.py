"""Checks `valuerl serve` with openpi-client's own `WebsocketClientPolicy` (used by the gated
test `openpi_client_drives_the_served_policy` in crates/valuerl/tests/cli.rs).

Reads requests (lists of floats by feature name) from --requests, sends each as float32
arrays, and writes the metadata and every reply's actions to --out. Also checks that a
request with a wrong shape raises openpi-client's RuntimeError and that the connection then
still serves.
"""

import argparse
import json

import numpy as np
from openpi_client import websocket_client_policy


def plain(x):
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--requests", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    with open(args.requests) as f:
        requests = json.load(f)
    client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
    meta = client.get_server_metadata()
    replies = []
    for req in requests:
        obs = {k: np.asarray(v, dtype=np.float32) for k, v in req.items()}
        reply = client.infer(obs)
        actions = reply["actions"]
        assert isinstance(actions, np.ndarray) and actions.dtype == np.float32, type(actions)
        replies.append({"shape": list(actions.shape), "actions": actions.tolist(),
                        "timing": plain(reply["server_timing"])})
    error = None
    try:
        client.infer({"observation.state": np.zeros(1, np.float32)})
    except RuntimeError as e:
        error = str(e)
    again = client.infer({k: np.asarray(v, dtype=np.float32) for k, v in requests[0].items()})
    with open(args.out, "w") as f:
        json.dump({"metadata": plain(meta), "replies": replies, "error": error,
                   "after_error": again["actions"].tolist()}, f)


if __name__ == "__main__":
    main()
