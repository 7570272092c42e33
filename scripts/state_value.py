#!/usr/bin/env python3
"""The value of state dependence on sets 1-3 (docs/results.md, "State dependence"): runs
`robocluster state-value` with the budget below on each set, then Market's 1000-mission
evaluation, and writes `sv{S}-{N}.json` and `state_value-{N}.md` (the table) into OUT,
N the missions per trial.

    cargo build --release -p robocluster-trainer
    scripts/state_value.py [--bin target/release/robocluster] [--out DIR] [--trial-missions N]
                           [--sets 1,2,3] [--render-only]
"""
import argparse
import json
import os
import subprocess

from model_readings import evaluate

SEARCH = ["--max-trials", "150", "--restarts", "2", "--passes", "3", "--seed", "0",
          "--eval-missions", "1000"]


def levels(xs):
    return ",".join(str(x) for x in xs)


def pct(ev):
    lo, hi = ev["failure_rate_ci95"]
    return f"{100 * ev['failure_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/release/robocluster")
    ap.add_argument("--out", default="target/state-value")
    ap.add_argument("--trial-missions", type=int, default=100,
                    help="missions per trial of both searches (the budget is 150 trials)")
    ap.add_argument("--sets", default="1,2,3")
    ap.add_argument("--render-only", action="store_true",
                    help="render the table from OUT/sv{S}-{N}.json without searching")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    md = ["| set | Market | best static (levels) | its failures | best switching policy "
          "| its failures | search missions (each) |", "|---|---|---|---|---|---|---|"]
    n = args.trial_missions
    for s in [int(x) for x in args.sets.split(",")]:
        path = os.path.join(args.out, f"sv{s}-{n}.json")
        if not args.render_only:
            subprocess.run([args.bin, "state-value", "--set", str(s), "--missions", str(n),
                            *SEARCH, "--out", path], check=True)
        with open(path) as f:
            sv = json.load(f)
        st, sw = sv["static_best"], sv["switching_best"]
        m = evaluate(args.bin, None, "market", s, 1000)
        switch = (f"{levels(sw['below'])} below {sw['feature'].replace('_', ' ')} "
                  f"{sw['level']}, {levels(sw['above'])} above")
        md.append(f"| {s} | {100 * m['failure_rate']:.1f} % | {levels(st['below'])} "
                  f"| {pct(st['evaluation'])} | {switch} | {pct(sw['evaluation'])} "
                  f"| {st['search_missions']} / {sw['search_missions']} |")
    tmp = os.path.join(args.out, f".state_value-{n}.md.tmp")
    with open(tmp, "w") as f:
        f.write("\n".join(md) + "\n")
    os.replace(tmp, os.path.join(args.out, f"state_value-{n}.md"))
    print("\n".join(md))


if __name__ == "__main__":
    main()
