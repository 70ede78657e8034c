#!/usr/bin/env python3
"""Round-trip latency of a running policy server through openpi-client.

Starts N client threads, each with its own `WebsocketClientPolicy`, that send R requests
built from the server's metadata (random values of the listed shapes and dtypes) one after
another, and prints one JSON line: clients, requests, median / p99 round trip in ms (each
request timed from `infer` call to decoded reply), the server's median `infer_ms`, and the
aggregate requests per second.

    valuerl serve --policy RUN --port 8000 &
    python bench/serve_latency.py --port 8000 --clients 1 --requests 500
    python bench/serve_latency.py --port 8000 --clients 16 --requests 200
"""
import argparse
import json
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy


def request(meta, rng):
    out = {}
    for key, f in meta["observation"].items():
        if f.get("optional"):
            continue
        shape = tuple(f["shape"])
        if f["dtype"] == "uint8":
            out[key] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:
            out[key] = rng.standard_normal(shape).astype(np.float32)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--clients", type=int, default=1)
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    args = ap.parse_args()
    times, infer, lock = [], [], threading.Lock()

    def client(i):
        c = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
        rng = np.random.default_rng(i)
        meta = c.get_server_metadata()
        reqs = [request(meta, rng) for _ in range(8)]
        mine, server = [], []
        for k in range(args.warmup + args.requests):
            t0 = time.perf_counter()
            r = c.infer(reqs[k % len(reqs)])
            dt = (time.perf_counter() - t0) * 1e3
            if k >= args.warmup:
                mine.append(dt)
                server.append(r["server_timing"]["infer_ms"])
        with lock:
            times.extend(mine)
            infer.extend(server)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(args.clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    t = np.asarray(times)
    print(json.dumps({
        "clients": args.clients,
        "requests": len(t),
        "round_trip_median_ms": round(float(np.median(t)), 3),
        "round_trip_p99_ms": round(float(np.percentile(t, 99)), 3),
        "server_infer_median_ms": round(float(np.median(infer)), 3),
        "requests_per_s": round(len(t) / wall, 1),
    }))


if __name__ == "__main__":
    main()
