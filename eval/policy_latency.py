#!/usr/bin/env python3
"""Latency and throughput of a policy server, measured from the client side with openpi's own client.

Sends the same observation (random frames at the server's stored frame size, a random state, one
prompt) `--requests` times after `--warmup` unmeasured requests, and prints one JSON line: the
round-trip time per chunk (mean, p50, p95, in ms), the server's own `infer_ms` for the same requests,
and actions per second (chunk length / round trip, i.e. what a client that executes the whole chunk
gets).  The simulator is not involved, so this is the policy's serving speed alone.

    python eval/policy_latency.py --port 8000 --requests 50 --prompt "put the black bowl on the plate"
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--requests", type=int, default=50)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--prompt", default="pick up the black bowl and place it on the plate")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.requests < 1 or args.warmup < 0:
        p.error("--requests must be >= 1 and --warmup >= 0")

    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    warnings.filterwarnings("ignore", message=r"connect\(\) must be used as a context manager")
    client = WebsocketClientPolicy(args.host, args.port)
    metadata = client.get_server_metadata()
    height, width = metadata.get("frame_size", (256, 256))
    rng = np.random.default_rng(args.seed)
    observation = {
        "observation/image": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(int(metadata.get("state_dim", 8))).astype(np.float32),
        "prompt": args.prompt,
    }
    for _ in range(args.warmup):
        client.infer(observation)
    round_trip, server, chunk = [], [], 0
    for _ in range(args.requests):
        start = time.perf_counter()
        reply = client.infer(observation)
        round_trip.append(1e3 * (time.perf_counter() - start))
        server.append(float(reply.get("server_timing", {}).get("infer_ms", float("nan"))))
        chunk = len(reply["actions"])
    ms = np.asarray(round_trip)
    result = {
        "requests": args.requests,
        "frame_size": [height, width],
        "chunk_length": chunk,
        "round_trip_ms": {
            "mean": round(float(ms.mean()), 3),
            "p50": round(float(np.percentile(ms, 50)), 3),
            "p95": round(float(np.percentile(ms, 95)), 3),
        },
        "server_infer_ms_mean": round(float(np.nanmean(server)), 3),
        "actions_per_s": round(chunk * len(ms) / (ms.sum() / 1e3), 1),
        "checkpoint": metadata.get("checkpoint"),
        "image_size": metadata.get("image_size"),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
