"""Latency of one single-robot `OnnxPolicy` call (window push + onnxruntime run) on one CPU thread.

    python benchmarks/onnx_latency.py --onnx go2w.onnx
    python benchmarks/onnx_latency.py --policy runs/.../policy.pt   # exports to a temporary file first

Prints one JSON line. The numbers are for this machine's CPU; the robot's Jetson Orin NX has to be
measured on the robot.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np

WARMUP = 200  # onnxruntime's first calls allocate and plan: not what the control loop sees


def measure(path: str, calls: int, seed: int = 0) -> dict:
    from mujica.deploy.onnx_policy import OnnxPolicy

    policy = OnnxPolicy(path, threads=1)
    rng = np.random.default_rng(seed)
    # realistic enough: scaled observations are O(1); drawn beforehand so only the call is timed
    obs = (rng.standard_normal((WARMUP + calls, policy.num_obs)) * 0.5).astype(np.float32)
    policy.reset()
    for row in obs[:WARMUP]:
        policy(row)
    times = np.empty(calls)
    for i, row in enumerate(obs[WARMUP:]):
        start = time.perf_counter()
        policy(row)
        times[i] = time.perf_counter() - start
    ms = times * 1e3
    return {"p50_ms": round(float(np.percentile(ms, 50)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "mean_ms": round(float(ms.mean()), 4), "calls": calls, "threads": 1,
            "cpu": platform.processor() or platform.machine(),
            "note": "one core of this x86 machine; the Jetson Orin NX is not measurable here"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--onnx", help="an exported policy (.onnx)")
    source.add_argument("--policy", help="a policy file or checkpoint, exported to a temporary file first")
    parser.add_argument("--calls", type=int, default=10_000)
    args = parser.parse_args(argv)
    if args.onnx:
        print(json.dumps(measure(args.onnx, args.calls)))
        return 0
    from mujica.deploy.export import export_onnx

    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "policy.onnx")
        export_onnx(args.policy, path)
        print(json.dumps(measure(path, args.calls)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
