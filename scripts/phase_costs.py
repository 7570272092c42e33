#!/usr/bin/env python3
"""Summarize a reproduction's timing.json by kind of phase (docs/scale.md, "What the phases
cost"): count, total and largest recorded wall time per kind, and the stage it runs in.

    scripts/phase_costs.py RESULTS_DIR [RESULTS_DIR...]

Recorded times are wall seconds of each phase as it ran: evaluations use every core
(rayon), trainings one core each (two at a time in one process), so core-seconds are about
`threads x seconds` for evaluations and `seconds` for trainings.
"""
import json
import sys

KINDS = [  # (prefix, kind, stage)
    ("train-", "training", 1),
    ("static-search-", "static search", 1),
    ("export-", "int8 export", 2),
    ("firmware-", "firmware evaluation", 3),
    ("sweep-bdq-", "sweep point, BDQ", 2),
    ("sweep-", "sweep point, Market", 1),
    ("local-", "baseline", 1),
    ("market-", "baseline", 1),
    ("static-", "static evaluation", 2),
    ("", "learned evaluation", 2),
]


def kind_of(name):
    for prefix, kind, stage in KINDS:
        if name.startswith(prefix):
            return kind, stage
    raise ValueError(name)


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for d in sys.argv[1:]:
        with open(f"{d}/timing.json") as f:
            t = json.load(f)
        rows = {}
        for name, secs in t["phase_seconds"].items():
            kind, stage = kind_of(name)
            r = rows.setdefault((stage, kind), [0, 0.0, 0.0])
            r[0] += 1
            r[1] += secs
            r[2] = max(r[2], secs)
        total = sum(r[1] for r in rows.values())
        print(f"{d}: {len(t['phase_seconds'])} phases, {total:.0f} s recorded "
              f"(this invocation: {t['seconds']:.0f} s)\n")
        print("| stage | kind | phases | total s | largest s |")
        print("|---|---|---|---|---|")
        for (stage, kind), (n, s, m) in sorted(rows.items()):
            print(f"| {stage} | {kind} | {n} | {s:.0f} | {m:.1f} |")
        print()


if __name__ == "__main__":
    main()
