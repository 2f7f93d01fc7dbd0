"""Env steps per second from Python against the native simulator and highway-env, in one run.

    python python/bench/throughput.py --binary target/release/dynadreamer [--seconds 10]
        [--highway-env] [--out results/python/throughput.json]

Measures, each on one core:
- `dynadreamer bench sim --bev 128`: the native `DrivingEnv::step` (urban, 30 NPCs, 128² BEV);
- `DynaDreamer/Urban-v0` at 128² through `gym.make` (with Gymnasium's default wrappers), and
  the bare env, stepped with a fixed action so the figure is the env's own cost;
- Gymnasium's synchronous vector env over 1, 8 and 32 of them (steps of all envs per second);
- with `--highway-env`: highway-env's `highway-v0` with 128² grayscale image observations
  (`pip install highway-env` first; it is not a dependency of this package).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np

import dynadreamer  # noqa: F401  (registers the environments)


def steps_per_second(env, seconds: float, action, vector: bool = False) -> float:
    """Env steps per second of time spent in `step` (resets excluded, as `bench sim` excludes
    them), with a fixed `action`."""
    env.reset(seed=0)
    steps, stepping = 0, 0.0
    while stepping < seconds:
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        stepping += time.perf_counter() - start
        if vector:
            steps += len(terminated)
        else:
            steps += 1
            if terminated or truncated:
                env.reset()
    return steps / stepping


def native(binary: str, seconds: float) -> dict:
    out = subprocess.run(
        [binary, "bench", "sim", "--bev", "128", "--seconds", str(seconds), "--json"],
        check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(out)


def highway_env(seconds: float) -> float:
    # pygame draws the image observations; without a display it must draw off screen.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import highway_env  # noqa: F401

    env = gym.make(
        "highway-v0",
        config={
            "offscreen_rendering": True,
            "observation": {
                "type": "GrayscaleObservation",
                "observation_shape": (128, 128),
                "stack_size": 1,
                "weights": [0.2989, 0.5870, 0.1140],
            },
            "action": {"type": "ContinuousAction"},
        },
    )
    return steps_per_second(env, seconds, np.zeros(2, dtype=np.float32))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--binary", default="target/release/dynadreamer")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--highway-env", action="store_true")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    os.environ.setdefault("RAYON_NUM_THREADS", "1")

    action = np.array([0.3, 0.0], dtype=np.float32)
    report = {"native": native(args.binary, args.seconds)}
    report["python_make"] = steps_per_second(
        gym.make("DynaDreamer/Urban-v0", bev_size=128), args.seconds, action
    )
    report["python_bare"] = steps_per_second(
        dynadreamer.DrivingEnv("urban", bev_size=128), args.seconds, action
    )
    report["vector"] = {}
    for n in (1, 8, 32):
        envs = gym.make_vec("DynaDreamer/Urban-v0", num_envs=n, vectorization_mode="sync", bev_size=128)
        report["vector"][n] = steps_per_second(envs, args.seconds, np.tile(action, (n, 1)), vector=True)
        envs.close()
    if args.highway_env:
        report["highway_env"] = highway_env(args.seconds)

    native_rate = report["native"]["steps_per_sec_render"]
    print(f"native DrivingEnv::step (urban, {report['native']['npcs']} NPCs, 128² BEV): {native_rate:,.0f} steps/s")
    for key, label in (("python_make", "gym.make"), ("python_bare", "bare env")):
        rate = report[key]
        print(f"Python {label}: {rate:,.0f} steps/s ({100 * rate / native_rate:.0f} % of native)")
    for n, rate in report["vector"].items():
        print(f"SyncVectorEnv × {n}: {rate:,.0f} env steps/s")
    if "highway_env" in report:
        rate = report["highway_env"]
        print(f"highway-env highway-v0 (128² grayscale): {rate:,.1f} steps/s; ours is {report['python_make'] / rate:,.0f}×")
    if args.out:
        report["python"] = sys.version.split()[0]
        report["gymnasium"] = gym.__version__
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
