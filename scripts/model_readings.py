#!/usr/bin/env python3
"""Measure every reading of issue 14 (docs/model.md, section 3): Market on sets 1-3 and
Local at 325 / 3250 Wh on the defaults, then the default with one setting changed back at a
time. Writes `readings.csv` and `readings.md` (the table docs/model.md quotes) into OUT.

    cargo build --release -p robocluster-trainer
    scripts/model_readings.py [--bin target/release/robocluster] [--out DIR] [--missions 1000]

Every number comes from `robocluster evaluate ... --seed 0` on the settings written by
`robocluster config --default` with the one line changed; nothing is typed in.
"""
import argparse
import csv
import functools
import json
import os
import subprocess
import sys
import tempfile

# (name, issue-14 point, the setting line that gives the other reading)
READINGS = [
    ("defaults", "-", None),
    ("p_none as a weight", "1", "p_none_as_weight = true"),
    ("Table III printed", "2", 'effect_reading = "printed"'),
    ("divide by 1 + K", "3", 'area_slowdown = "divide"'),
    ("relative thresholds", "4", "relative_thresholds = true"),
    ("no local load", "6", "local_cpu = 0.0\nlocal_cpu_path = 0.0"),
    ("workers follow the path", "7", "workers_follow_path = true"),
    ("exact area", "8", 'area_view = "exact"'),
]
TYPES = ["exploration", "search", "rescue", "path_planning", "merging"]


@functools.lru_cache(maxsize=None)
def default_config(binary):
    """`robocluster config --default`'s text (read once per binary)."""
    return subprocess.run([binary, "config", "--default"], check=True,
                          capture_output=True, text=True).stdout


def config_with(binary, change):
    text = default_config(binary)
    if change:
        keys = {line.split("=")[0].strip() for line in change.splitlines()}
        lines = [l for l in text.splitlines() if l.split("=")[0].strip() not in keys]
        text = "\n".join(lines) + "\n" + change + "\n"
    return text


def evaluate(binary, cfg_path, method, task_set, missions, battery=None):
    """The JSON summary of `robocluster evaluate ... --seed 0` (`cfg_path` None: the
    built-in settings); scripts/state_value.py uses it too."""
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "run.json")
        cmd = [binary, "evaluate", "--method", method, "--set", str(task_set),
               "--missions", str(missions), "--seed", "0", "--out", out]
        if cfg_path is not None:
            cmd += ["--config", cfg_path]
        if battery is not None:
            cmd += ["--battery", str(battery)]
        subprocess.run(cmd, check=True, capture_output=True)
        with open(out) as f:
            return json.load(f)["summary"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/release/robocluster")
    ap.add_argument("--out", default="target/model-readings")
    ap.add_argument("--missions", type=int, default=1000)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for name, point, change in READINGS:
            cfg = os.path.join(d, "settings.toml")
            with open(cfg, "w") as f:
                f.write(config_with(args.bin, change))
            runs = [("market", s, None) for s in (1, 2, 3)]
            if change is None:
                runs += [("local", s, b) for b in (325, 3250) for s in (1, 2, 3)]
            for method, s, battery in runs:
                r = evaluate(args.bin, cfg, method, s, args.missions, battery)
                lo, hi = r["failure_rate_ci95"]
                rows.append({
                    "reading": name, "point": point, "method": method, "set": s,
                    "battery_wh": battery or 325, "failure_rate": r["failure_rate"],
                    "ci_lo": lo, "ci_hi": hi, "mean_iterations": r["mean_iterations"],
                    "averaged_over": r["averaged_over"],
                    **{t: r["tasks_per_type"][t] for t in TYPES},
                    "mean_cpu_load": r["mean_cpu_load"], "mean_memory_load": r["mean_memory_load"],
                    "final_battery_mean_wh": r["final_battery_wh"]["mean"],
                })
                print(f"{name:26} {method:6} set {s} {battery or 325:5} Wh: "
                      f"{100 * r['failure_rate']:5.1f} %", file=sys.stderr)
    tmp = os.path.join(args.out, ".readings.csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, os.path.join(args.out, "readings.csv"))
    md = ["| reading (point) | Market failures, sets 1 / 2 / 3 | Table IX set 1 (successful "
          "missions): E / S / R / P / M "
          "| mean CPU load, set 3 |", "|---|---|---|---|"]
    for name, point, _ in READINGS:
        m = {r["set"]: r for r in rows if r["reading"] == name and r["method"] == "market"}
        fails = " / ".join(f"{100 * m[s]['failure_rate']:.1f} %" for s in (1, 2, 3))
        tasks = " / ".join(f"{m[1][t]:.1f}" for t in TYPES)
        if m[1]["averaged_over"] != "successful":
            tasks += f" ({m[1]['averaged_over']} missions: none succeeded)"
        md.append(f"| {name} ({point}) | {fails} | {tasks} | {100 * m[3]['mean_cpu_load']:.1f} % |")
    md += ["", "| Local | set 1 | set 2 | set 3 |", "|---|---|---|---|"]
    for b in (325, 3250):
        cells = []
        for s in (1, 2, 3):
            r = next(r for r in rows if r["method"] == "local" and r["set"] == s
                     and r["battery_wh"] == b)
            cells.append(f"{100 * r['failure_rate']:.1f} %, {r['mean_iterations']:.1f} it "
                         f"({r['averaged_over']})")
        md.append(f"| {b} Wh | " + " | ".join(cells) + " |")
    tmp = os.path.join(args.out, ".readings.md.tmp")
    with open(tmp, "w") as f:
        f.write("\n".join(md) + "\n")
    os.replace(tmp, os.path.join(args.out, "readings.md"))
    print("\n".join(md))


if __name__ == "__main__":
    main()
