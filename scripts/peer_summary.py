#!/usr/bin/env python3
"""Summarises scripts/peer_sb3.py's result files for docs/results.md ("Peer baseline"): one
Markdown row per training budget and set, SB3 PPO's failure rate on the 1000 evaluation missions
(mean and min-max over the training seeds found, then each seed), beside the best fixed rule of
the same set when scripts/protocol_runs.sh's `S` job is in RULE_DIR.

Usage: python3 scripts/peer_summary.py PPO_DIR [RULE_DIR]
PPO_DIR holds ppo{BUDGET}-set{S}-s{SEED}.json (scripts/peer_sb3.py --out).
"""
import glob
import json
import os
import re
import sys


def rate(path):
    with open(path) as f:
        return 100 * json.load(f)["summary"]["failure_rate"]


def main(ppo_dir, rule_dir=None):
    found = {}
    for path in glob.glob(os.path.join(ppo_dir, "ppo*-set*-s*.json")):
        m = re.fullmatch(r"ppo(\d+)-set(\d)-s(\d+)\.json", os.path.basename(path))
        if m:
            found.setdefault((int(m[1]), int(m[2])), []).append((int(m[3]), rate(path)))
    print("| training missions | set | seeds | PPO failed, 1000 evaluation missions: mean (min-max) "
          "| per seed | best fixed rule |")
    print("|---|---|---|---|---|---|")
    for (budget, s), runs in sorted(found.items()):
        runs.sort()
        xs = [x for _, x in runs]
        rule = "-"
        if rule_dir:
            p = os.path.join(rule_dir, f"S-set{s}-s0", "eval.json")
            if os.path.exists(p):
                rule = f"{rate(p):.1f}"
        per_seed = ", ".join(f"{k}: {x:.1f}" for k, x in runs)
        print(f"| {budget} | {s} | {len(xs)} | {sum(xs) / len(xs):.1f} ({min(xs):.1f}-{max(xs):.1f}) "
              f"| {per_seed} | {rule} |")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    main(*sys.argv[1:])
