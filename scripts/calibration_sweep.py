#!/usr/bin/env python3
"""Can the model's free parameters meet issue 14's calibration targets all at once?

A grid over the three settings the paper leaves free and that move Market's failures and
Table IX's counts most (docs/model.md, sections 2 and 3): `path_need_per_job` (j_i, eq. 8),
`merge_need_per_task` (T_i, eq. 9) and the path speed (`speed_exploration_kmh` =
`speed_rescue_kmh`), then the cruise speed (`speed_cruise_kmh`, the time-proportional share of
the energy) against the path speed at the default needs. At each point: Market on sets 1-3 (failure rate) and Table IX's five
counts on set 1 (successful missions), from `robocluster evaluate --method market --missions
N --seed 0 --config FILE`, the defaults with only those lines changed. Targets: Market 60-85 %
on every set; every Table IX count within 15 % of the paper's Market column.

    cargo build --release -p robocluster-trainer
    scripts/calibration_sweep.py [--bin target/release/robocluster] [--out DIR] [--missions 1000]

Writes `sweep.csv` and `sweep.md` into OUT (default target/calibration-sweep) and prints the
summary. The paper's column is the target, not a result: every measured number comes from a
run.
"""
import argparse
import csv
import io
import itertools
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from model_readings import TYPES, config_with, evaluate  # noqa: E402

# Table IX, Market column (set 1): the calibration target.
PAPER_MARKET = {"exploration": 49.1, "search": 53.8, "rescue": 48.8, "path_planning": 72.0,
                "merging": 108.5}
J_I = [0.04, 0.05, 0.055, 0.06, 0.065, 0.07, 0.08]
T_I = [0.04, 0.05, 0.055, 0.06, 0.065, 0.07]
PATH_KMH = [7.0, 7.2, 7.3, 7.4, 7.5]
CRUISE_KMH = 5.0
# The second grid: cruise speed against path speed, needs at their defaults.
SPEED_GRID = [(0.05, 0.05, v, c) for c in (5.5, 6.0, 6.3) for v in (6.5, 7.0, 7.2, 7.4)]
GRID = [(j, t, v, CRUISE_KMH) for j, t, v in itertools.product(J_I, T_I, PATH_KMH)] + SPEED_GRID
RATE_RANGE = (0.60, 0.85)
COUNT_TOLERANCE = 0.15


def measure(binary, d, j, t, v, c, missions):
    change = (f"path_need_per_job = {j}\nmerge_need_per_task = {t}\n"
              f"speed_exploration_kmh = {v}\nspeed_rescue_kmh = {v}\nspeed_cruise_kmh = {c}")
    cfg = os.path.join(d, "settings.toml")
    with open(cfg, "w") as f:
        f.write(config_with(binary, change))
    row = {"j_i": j, "T_i": t, "path_kmh": v, "cruise_kmh": c}
    for s in (1, 2, 3):
        r = evaluate(binary, cfg, "market", s, missions)
        row[f"market_set{s}"] = r["failure_rate"]
        if s == 1:
            for ty in TYPES:
                row[ty] = r["tasks_per_type"][ty]
    row["rates_ok"] = all(RATE_RANGE[0] <= row[f"market_set{s}"] <= RATE_RANGE[1]
                          for s in (1, 2, 3))
    row["counts_ok"] = all(abs(row[ty] / PAPER_MARKET[ty] - 1) <= COUNT_TOLERANCE
                           for ty in TYPES)
    return row


def summary(rows):
    dev = lambda r, ty: 100 * (r[ty] / PAPER_MARKET[ty] - 1)  # noqa: E731
    both = [r for r in rows if r["rates_ok"] and r["counts_ok"]]
    pe_ok = [r for r in rows if abs(dev(r, "path_planning")) <= 15 and abs(dev(r, "merging")) <= 15]
    lines = [f"{len(rows)} grid points (j_i {J_I} x T_i {T_I} x path speed {PATH_KMH} km/h at "
             f"cruise {CRUISE_KMH} km/h; then cruise 5.5 / 6.0 / 6.3 x path 6.5-7.4 km/h at "
             f"j_i = T_i = 0.05)",
             f"- Market 60-85 % on every set: {sum(r['rates_ok'] for r in rows)} points",
             f"- every Table IX count within 15 %: {sum(r['counts_ok'] for r in rows)} points",
             f"- both: {len(both)} points",
             f"- path planning and merging within 15 %: {len(pe_ok)} points; exploration there "
             f"{min(dev(r, 'exploration') for r in pe_ok):+.0f} % to "
             f"{max(dev(r, 'exploration') for r in pe_ok):+.0f} %" if pe_ok else
             "- path planning and merging within 15 %: no point",
             "- set 1 minus set 3 (Market), points with set 1 in 60-85 %: " + ", ".join(
                 f"{100 * (r['market_set1'] - r['market_set3']):.0f}"
                 for r in rows if RATE_RANGE[0] <= r["market_set1"] <= RATE_RANGE[1]) + " points",
             "", "Points with Market's set 1 in 60-85 %:", "",
             "| j_i | T_i | path km/h | cruise km/h | Market 1 / 2 / 3 | E / S / R / P / M vs paper |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        if not (RATE_RANGE[0] <= r["market_set1"] <= RATE_RANGE[1]):
            continue
        rates = " / ".join(f"{100 * r[f'market_set{s}']:.1f} %" for s in (1, 2, 3))
        devs = " / ".join(f"{dev(r, ty):+.0f} %" for ty in TYPES)
        lines.append(f"| {r['j_i']} | {r['T_i']} | {r['path_kmh']} | {r['cruise_kmh']} | {rates} "
                     f"| {devs} |")
    return "\n".join(lines)


def write_atomic(path, text):
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        f.write(text)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/release/robocluster")
    ap.add_argument("--out", default="target/calibration-sweep")
    ap.add_argument("--missions", type=int, default=1000)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for j, t, v, c in GRID:
            rows.append(measure(args.bin, d, j, t, v, c, args.missions))
            r = rows[-1]
            print(f"j_i {j} T_i {t} path {v} cruise {c} km/h: " + " / ".join(
                f"{100 * r[f'market_set{s}']:.1f}" for s in (1, 2, 3)), file=sys.stderr)
    table = io.StringIO()
    w = csv.DictWriter(table, fieldnames=list(rows[0].keys()), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_atomic(os.path.join(args.out, "sweep.csv"), table.getvalue())
    text = summary(rows)
    write_atomic(os.path.join(args.out, "sweep.md"), text + "\n")
    print(text)


if __name__ == "__main__":
    main()
