#!/usr/bin/env python3
"""A peer baseline nobody here wrote: Stable-Baselines3 PPO on the robocluster environment.

Usage (in a virtual environment with the `robocluster` wheel, stable-baselines3 and torch):
    scripts/peer_sb3.py --set 1 --train-missions 40 --train-seed 0 --out ppo-set1.json
    scripts/peer_sb3.py --set 1 --train-missions 400 --train-seed 0 --out ppo400-set1.json

PPO (MultiDiscrete action, MlpPolicy) trains on exactly --train-missions missions, the budget of
the project's protocols (40 missions as in the paper, 400 for the longer one), then decides
greedily (deterministic=True) on --eval-missions evaluation missions: mission k is seeded
derive_seed(--eval-seed, k), the missions of `robocluster evaluate --seed EVAL_SEED --missions N`
(default: --eval-seed 1, 1000 missions). It prints the failure rate with its 95 % Wilson interval
(the CLI's own `summarize`) and, for reference, Market's on the same missions, and writes the
per-mission rows and summary in the schema of `robocluster evaluate --out` (.json or .csv).

Choices (docs/results.md, "Peer baseline"): SB3's PPO defaults except n_steps = 256 and
batch_size = 64, so that a 40-mission budget (about 2 200 auctions) makes several updates rather
than the single one of n_steps = 2048; the training missions are seeded
derive_seed(derive_seed(TRAIN_SEED, PPO_TAG), k), never an evaluation mission; torch, numpy and
Python's generators are seeded with TRAIN_SEED. Nothing is tuned on the evaluation missions.
"""

import argparse
import sys
import time

import numpy as np

import robocluster

# Tag of the PPO training missions' seed stream (distinct from the evaluation seeds).
PPO_TAG = 0x5B3_99


def parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--set", type=int, default=1, choices=(1, 2, 3))
    p.add_argument("--battery", type=float, default=325.0, help="Wh per USV (Table VI: 325)")
    p.add_argument("--train-missions", type=int, default=40)
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--eval-missions", type=int, default=1000)
    p.add_argument("--eval-seed", type=int, default=1)
    p.add_argument("--out", help="write the evaluation rows and summary here (.json or .csv)")
    a = p.parse_args()
    if a.train_missions < 1 or a.eval_missions < 1:
        p.error("--train-missions and --eval-missions must be at least 1")
    return a


def train(a):
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(a.train_seed)
    env = robocluster.MissionEnv(set=a.set, battery_wh=a.battery,
                                 seed=robocluster.derive_seed(a.train_seed, PPO_TAG))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, verbose=0)
    stop = StopTrainingOnMaxEpisodes(max_episodes=a.train_missions, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=10**9, callback=stop)
    return model, time.perf_counter() - t0


def evaluate(a, decide, width=100):
    """Mission k of `robocluster evaluate --seed EVAL_SEED` is seeded derive_seed(EVAL_SEED, k);
    `width` of them run side by side, so that `decide` sees a batch of observations (N, 43) and
    answers a batch of actions (N, 7): one forward pass of the policy per auction round, not
    one per mission. The rows come back in mission order."""
    rows = [None] * a.eval_missions
    envs = [robocluster.MissionEnv(set=a.set, battery_wh=a.battery)
            for _ in range(min(width, a.eval_missions))]
    next_mission = 0
    live = []  # (env, mission index, observation)

    def start(env):
        nonlocal next_mission
        k = next_mission
        next_mission += 1
        obs, _ = env.reset(options={"mission_seed": robocluster.derive_seed(a.eval_seed, k)})
        return env, k, obs

    live = [start(env) for env in envs]
    while live:
        actions = decide(np.stack([obs for _, _, obs in live]))
        still = []
        for (env, k, _), action in zip(live, actions):
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                rows[k] = info["metrics"]
                if next_mission < a.eval_missions:
                    still.append(start(env))
            else:
                still.append((env, k, obs))
        live = still
    return rows


def line(name, s):
    lo, hi = s["failure_rate_ci95"]
    return (f"{name}: failure rate {100 * s['failure_rate']:.1f} % (95 % CI {100 * lo:.1f}-{100 * hi:.1f} %), "
            f"{s['failures']} of {s['missions']}; mean iterations {s['mean_iterations']:.1f}")


def main():
    a = parse()
    model, secs = train(a)
    steps = model.num_timesteps
    print(f"ppo (sb3), set {a.set}, {a.battery:g} Wh: trained on {a.train_missions} missions "
          f"({steps} auctions, train seed {a.train_seed}) in {secs:.1f} s")
    rows = evaluate(a, lambda obs: model.predict(obs, deterministic=True)[0])
    summary = robocluster.write_results(a.out, rows) if a.out else robocluster.summarize(rows)
    print(line(f"ppo, {a.eval_missions} evaluation missions (evaluate --seed {a.eval_seed})", summary))
    market = robocluster.summarize(evaluate(a, robocluster.MarketPolicy()))
    print(line("market, the same missions", market))
    if a.out:
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
