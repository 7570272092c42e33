#!/usr/bin/env python3
"""Environment steps per second of the robocluster Gymnasium environment, from Python.

Usage: scripts/gym_speed.py [SECONDS_PER_FIGURE]   (default 3)

Needs the `robocluster` wheel installed (host-trainer/gym; scripts/test.sh builds one into
target/gym-venv). One step is one auction. Every figure steps the set-1 mission with the Market
action (keep everything, no threshold) from seed 0, episodes restarting as they end, and counts
environment steps: for the vectorized form, N per call. It prints one line per figure; the
figures are in docs/PERFORMANCE.md with the build they were taken on.
"""

import os
import sys
import time

import numpy as np

import robocluster


def timed(seconds, step):
    """Calls `step` (which returns the env steps it made) for about `seconds`; steps per second."""
    steps, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        steps += step()
    return steps / elapsed


def single(seconds):
    env = robocluster.MissionEnv(set=1)
    env.reset(seed=0)
    action = np.array(robocluster.MARKET_ACTION, dtype=np.int64)

    def step():
        for _ in range(100):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return 100

    return timed(seconds, step)


def vectorized(n, seconds):
    env = robocluster.VecMissionEnv(n, set=1)
    env.reset(seed=0)
    actions = np.tile(np.array(robocluster.MARKET_ACTION, dtype=np.int64), (n, 1))

    def step():
        env.step(actions)
        return n

    return timed(seconds, step)


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 3.0
    print(f"robocluster {robocluster.__version__}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, "
          f"{seconds:g} s per figure, set 1, Market action")
    print(f"single MissionEnv.step: {single(seconds):,.0f} steps/s")
    for n in (1, 16, 64, 256):
        print(f"VecMissionEnv({n}).step: {vectorized(n, seconds):,.0f} env steps/s")


if __name__ == "__main__":
    main()
