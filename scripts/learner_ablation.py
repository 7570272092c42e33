#!/usr/bin/env python3
"""Summarise the runs of scripts/learner_ablation.sh: OUT/ablation.csv (one line per row,
model and training seed) and a Markdown table on stdout (per row and model: mean, min and max
failure rate over the seeds, and the share of dead units of the model evaluated).

The dead shares are read from the run's train_log.csv at the mission the model was taken
(the last mission, or the best selection's); 'dead' is the mean of the trunk's last layer and
the branch hidden layers' shares there, both also written to the CSV.
Usage: scripts/learner_ablation.py OUT_DIR
"""
import csv
import json
import os
import sys

ROWS = ["table-vii", "lr-1e-4", "huber", "xavier", "start-1000", "combined"]
LABEL = {
    "table-vii": "Table VII",
    "lr-1e-4": "lr 1e-4",
    "huber": "Huber loss (delta 1)",
    "xavier": "Xavier init, zero biases",
    "start-1000": "learning starts at 1000 transitions",
    "combined": "all four changes",
}


def main(out):
    lines = []
    for row in ROWS:
        base = os.path.join(out, row)
        if not os.path.isdir(base):
            continue
        for seed_dir in sorted(os.listdir(base)):
            d = os.path.join(base, seed_dir)
            train = json.load(open(os.path.join(d, "train.json")))
            log = list(csv.DictReader(open(os.path.join(d, "train_log.csv"))))
            for pick in ["last", "best"]:
                path = os.path.join(d, f"eval-{pick}.json")
                if not os.path.exists(path):
                    continue
                s = json.load(open(path))["summary"]
                at = len(log) if pick == "last" else train["result"]["best_mission"]
                h = log[at - 1]
                lines.append({
                    "row": row,
                    "model": pick,
                    "seed": train["seed"],
                    "model_mission": at,
                    "failure_rate": s["failure_rate"],
                    "mean_iterations": s["mean_iterations"],
                    "dead_trunk_out": float(h["dead_trunk_out"]),
                    "dead_branch": float(h["dead_branch"]),
                    "mean_abs_q": float(h["mean_abs_q"]),
                    "mean_q_gap": float(h["mean_q_gap"]),
                })
    with open(os.path.join(out, "ablation.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(lines[0].keys()) if lines else ["row"])
        w.writeheader()
        w.writerows(lines)
    print("| settings | model | seeds | failure mean | min | max | dead units (trunk out / branches) | mean Q gap |")
    print("|---|---|---|---|---|---|---|---|")
    for row in ROWS:
        for pick in ["last", "best"]:
            sel = [l for l in lines if l["row"] == row and l["model"] == pick]
            if not sel:
                continue
            f = [100 * l["failure_rate"] for l in sel]
            dt = sum(l["dead_trunk_out"] for l in sel) / len(sel)
            db = sum(l["dead_branch"] for l in sel) / len(sel)
            gap = sum(l["mean_q_gap"] for l in sel) / len(sel)
            seeds = ",".join(str(l["seed"]) for l in sel)
            print(f"| {LABEL[row]} | {pick} | {seeds} | {sum(f) / len(f):.1f} % | {min(f):.1f} % "
                  f"| {max(f):.1f} % | {100 * dt:.0f} % / {100 * db:.0f} % | {gap:.3f} |")
    static = os.path.join(out, "static")
    if os.path.exists(os.path.join(static, "eval.json")):
        levels = json.load(open(os.path.join(static, "tune.json")))["best"]["levels"]
        s = json.load(open(os.path.join(static, "eval.json")))["summary"]
        print(f"\nBest fixed rule {levels}: {100 * s['failure_rate']:.1f} % on the same 1000 missions.")


if __name__ == "__main__":
    main(sys.argv[1])
