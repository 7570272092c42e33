#!/usr/bin/env python3
"""Summarises scripts/protocol_runs.sh's OUT_DIR for docs/results.md ("The robocluster
protocol"), printing two Markdown tables:

1. the ablation, on training seeds only: each run's greedy failure rate on its 100
   training-side selection missions (selection.csv), at the first and last evaluation and at
   the model `train` selected (optimistic: the lowest of the evaluations on those very
   missions), and the selected model on 1000 held-out missions (heldout.json, `evaluate
   --seed 99`), mean and min-max over the seeds of a row;
2. issue 15's levers, each the B recipe (no demonstrations) with one change: per seed, the
   selected model's failure rate on the 1000 held-out missions, against the best fixed rule
   of the set on the same missions (S-setS-s0/heldout.json), the training mission the model
   was selected after, and the training's wall time;
3. the protocol on the evaluation missions: each selected model's failure rate on the 1000
   evaluation missions (eval.json), per learner and set, against the best fixed rule of the
   same set, with the goal (at most the rule + 1 point, a spread over seeds of at most 5), and
   the last model of each run on the same missions (last-eval.json, `evaluate --pick last`)
   with the training mission each selected model is from.

Usage: python3 scripts/protocol_summary.py OUT_DIR
"""
import csv
import glob
import json
import os
import re
import sys

KINDS = {
    # R, M, A and X6-X10: the protocol as measured in docs/results.md, a learning step at
    # every auction (protocol_runs.sh pins it); X11 and X12 are the protocol since dcd1275.
    "R": "BDQ, robocluster protocol",
    "M": "MA-T, robocluster protocol",
    "A": "MA-S, robocluster protocol",
    "B": "BDQ, robocluster recipe without demonstrations",
    "T": "BDQ, issue 22's recipe, Table VII memory and target, 400 missions",
    "N": "BDQ, no demonstrations, 3-step returns",
    "G": "BDQ, no demonstrations, 2 gradient steps per auction",
    "L": "BDQ, no demonstrations, learning rate decayed to a tenth",
    "J": "BDQ, no demonstrations, joint exploration",
    "P": "BDQ, no demonstrations, prioritized replay",
    "K": "BDQ, no demonstrations, Boltzmann exploration",
    "Q": "BDQ, no demonstrations, reward without the weakest battery's term",
    "W": "BDQ, no demonstrations, reward with four times the weakest battery's term",
    "F": "BDQ, no demonstrations, reward with three times the failure penalty",
    "E": "BDQ, no demonstrations, reward with three times the success reward",
    "H": "BDQ, no demonstrations, reward with twice the progress weight",
    "I": "BDQ, no demonstrations, reward with four times the time cost",
    "O": "BDQ, no demonstrations, every reward weight divided by ten",
    "X1": "BDQ, no demonstrations, per-branch epsilon: thresholds over 200 missions, counts over 80",
    "X2": "BDQ, no demonstrations, per-branch epsilon: counts over 200 missions, thresholds over 80",
    "X3": "BDQ, no demonstrations, NoisyNet exploration (sigma_0 0.5)",
    "X5": "BDQ, no demonstrations, NoisyNet exploration, 400 missions",
    "D": "BDQ, no demonstrations, 400 missions",
    "C": "BDQ, no demonstrations, 400 missions, joint exploration and decayed learning rate",
    "U": "MA-T, robocluster recipe without demonstrations",
    "V": "MA-T, no demonstrations, 400 missions, decayed learning rate",
    "Y": "MA-T, no demonstrations, Boltzmann exploration",
    "Z": "MA-T, no demonstrations, learning rate decayed to a tenth",
    "X4": "MA-T, no demonstrations, NoisyNet exploration (sigma_0 0.5)",
    "X8": "MA-T, no demonstrations, NoisyNet exploration, 400 missions",
    "X6": "BDQ, robocluster protocol, NoisyNet exploration (sigma_0 0.5)",
    "X7": "MA-T, robocluster protocol, NoisyNet exploration (sigma_0 0.5)",
    "X9": "BDQ, robocluster protocol, NoisyNet exploration (sigma_0 2)",
    "X10": "BDQ, robocluster protocol, NoisyNet exploration (sigma_0 4)",
    "X11": "BDQ, robocluster protocol, a learning step every 4th auction",
    "X12": "MA-T, robocluster protocol, a learning step every 4th auction",
}
# The lever rows beside their baseline B, in table order.
LEVERS = ("B", "N", "G", "L", "J", "K", "P", "Q", "W", "F", "E", "H", "I", "O", "X1", "X2", "X3", "D", "X5", "C",
          "U", "V", "Y", "Z", "X4", "X8")
# The ablation rows: trained, evaluated on held-out training-side missions only: the levers,
# T (issue 22's recipe, a row of its own table), X6, X7, X9 and X10 (the protocol with NoisyNet),
# X11 and X12 (the protocol learning every 4th auction).
ABLATION = LEVERS + ("T", "X6", "X7", "X9", "X10", "X11", "X12")


def finished(d):
    """A run whose training is done: its last selection is at its plan's last mission."""
    rows = selections(d)
    try:
        with open(os.path.join(d, "train.json")) as f:
            missions = json.load(f)["missions"]
    except (OSError, ValueError, KeyError):
        return False
    return bool(rows) and int(rows[-1]["mission"]) == missions


def runs(out):
    found = {}
    for d in sorted(glob.glob(os.path.join(out, "*-set*-s*"))):
        m = re.fullmatch(rf"({'|'.join(KINDS)})-set(\d)-s(\d+)", os.path.basename(d))
        if m and finished(d):
            found.setdefault((m[1], int(m[2])), []).append(d)
    return found


def selections(d):
    path = os.path.join(d, "selection.csv")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return rows or None


def spread(xs):
    xs = [100 * x for x in xs]
    if not xs:
        return "-"
    return f"{sum(xs) / len(xs):.1f} ({min(xs):.1f}-{max(xs):.1f})"


def failure(path):
    with open(path) as f:
        return json.load(f)["summary"]["failure_rate"]


def main(out):
    found = runs(out)
    print("| set | row | seeds | first evaluation | last evaluation | selected model | "
          "selected model, 1000 held-out missions |")
    print("|---|---|---|---|---|---|---|")
    for (kind, s), dirs in sorted(found.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        sel = [r for r in map(selections, dirs) if r]
        if not sel:
            continue
        first = [float(r[0]["failure_rate"]) for r in sel]
        last = [float(r[-1]["failure_rate"]) for r in sel]
        best = [float([x for x in r if x["best"] == "true"][-1]["failure_rate"]) for r in sel]
        first_at = sorted({r[0]["mission"] for r in sel})
        last_at = sorted({r[-1]["mission"] for r in sel})
        held = [failure(os.path.join(d, "heldout.json")) for d in dirs
                if os.path.exists(os.path.join(d, "heldout.json"))]
        held_txt = spread(held) + ("" if len(held) == len(sel) else f" ({len(held)} seeds)")
        print(f"| {s} | {KINDS[kind]} | {len(sel)} | {spread(first)} (after {'/'.join(first_at)}) "
              f"| {spread(last)} (after {'/'.join(last_at)}) | {spread(best)} | {held_txt} |")
    print()
    lever_table(out, found)
    print()
    training_table(out, found)
    print()
    print("| set | learner | seeds | failed, 1000 evaluation missions: mean (min-max) | per seed | "
          "spread | best fixed rule | goal: at most rule + 1, spread at most 5 | "
          "selected after (missions) | last model, same missions |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (kind, s), dirs in sorted(found.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        if kind in ABLATION:
            continue
        done = [d for d in dirs if os.path.exists(os.path.join(d, "eval.json"))]
        evals = [failure(os.path.join(d, "eval.json")) for d in done]
        per_seed = seeds_text(done, evals)
        rule_path = os.path.join(out, f"S-set{s}-s0", "eval.json")
        rule = failure(rule_path) if os.path.exists(rule_path) else None
        if not evals:
            continue
        pts = [100 * x for x in evals]
        sp = max(pts) - min(pts)
        if rule is None:
            verdict, rule_txt = "no rule measured", "-"
        else:
            ok = max(pts) <= 100 * rule + 1.0 and sp <= 5.0 and len(pts) >= 5
            verdict = "met" if ok else ("missed" if len(pts) >= 5 else f"{len(pts)} of 5 seeds")
            if len(pts) < 5 and max(pts) > 100 * rule + 1.0:
                verdict = "missed"
            rule_txt = f"{100 * rule:.1f}"
        picked = []
        for d in done:
            with open(os.path.join(d, "train.json")) as f:
                picked.append(str(json.load(f).get("result", {}).get("best_mission", "-")))
        lasts = [failure(os.path.join(d, "last-eval.json")) for d in done
                 if os.path.exists(os.path.join(d, "last-eval.json"))]
        last_txt = spread(lasts) + ("" if len(lasts) == len(done) else f" ({len(lasts)} seeds)")
        print(f"| {s} | {KINDS[kind].split(',')[0]} | {len(pts)} | {spread(evals)} | {per_seed} | {sp:.1f} | "
              f"{rule_txt} | {verdict} | {', '.join(picked)} | {last_txt} |")


def wall_seconds(log):
    """The training's wall time, as `train` printed it ("trained ... in 64.9 s")."""
    try:
        with open(log) as f:
            m = re.search(r"^trained .* in ([0-9.]+) s", f.read(), re.M)
    except OSError:
        return "-"
    return f"{float(m[1]):.0f}" if m else "-"


def rows_of(found, kinds):
    """The runs of `kinds` in `found`, by set and then in the order of `kinds`."""
    rows = [(key, dirs) for key, dirs in found.items() if key[0] in kinds]
    return sorted(rows, key=lambda kv: (kv[0][1], kinds.index(kv[0][0])))


def seeds_text(dirs, rates):
    """`seed: rate %` for each run directory (`...-sK`) and its failure rate."""
    return ", ".join(f"{d.rsplit('-s', 1)[1]}: {100 * e:.1f}" for d, e in zip(dirs, rates))


def within_bound(rule, rates):
    """How many of `rates` are at most the rule's rate plus 1 point ("-" without a rule)."""
    return "-" if rule is None else str(sum(100 * h <= 100 * rule + 1.0 for h in rates))


def heldout_rule(out, s):
    """The best fixed rule's failure rate on set `s`'s held-out missions, if measured."""
    path = os.path.join(out, f"S-set{s}-s0", "heldout.json")
    return failure(path) if os.path.exists(path) else None


def lever_table(out, found):
    print("| set | row | seeds | held-out failure: mean (min-max) | per seed | seeds within the "
          "rule + 1 | best fixed rule, same missions | selected after (missions) | "
          "training wall time (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (kind, s), dirs in rows_of(found, LEVERS):
        done = [d for d in dirs if os.path.exists(os.path.join(d, "heldout.json"))]
        if not done:
            continue
        held = [failure(os.path.join(d, "heldout.json")) for d in done]
        per_seed = seeds_text(done, held)
        rule = heldout_rule(out, s)
        within = within_bound(rule, held)
        picked, walls = [], []
        for d in done:
            with open(os.path.join(d, "train.json")) as f:
                result = json.load(f).get("result", {})
            picked.append(str(result.get("best_mission", "-")))
            walls.append(wall_seconds(d + ".log"))
        rule_txt = "-" if rule is None else f"{100 * rule:.1f}"
        print(f"| {s} | {KINDS[kind]} | {len(done)} | {spread(held)} | {per_seed} | "
              f"{within} of {len(done)} | {rule_txt} | {', '.join(picked)} | {', '.join(walls)} |")


# The protocol's rows whose training itself is compared (exploration after demonstrations).
TRAINING = ("R", "M", "X6", "X7", "X9", "X10", "X11", "X12")


def training_table(out, found):
    """How the protocol's trainings went: training missions failed, the training log's mean
    gap between a branch's two best sub-actions after the first and the last mission, how
    many selections have another greedy outcome (failure rate, mean length) than mission 0's,
    the held-out missions per seed, and the last model on them where `last-heldout.json`
    exists (`evaluate --pick last --seed 99`)."""
    print("| set | row | seeds | training missions failed (per seed) | mean gap after the first / "
          "last mission | selections with another greedy outcome than mission 0's (per seed) | "
          "held-out failure, per seed | seeds within the rule + 1 | last model, held-out |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (kind, s), dirs in rows_of(found, TRAINING):
        failed, gaps, changed, held_dirs, lasts = [], [], [], [], []
        for d in dirs:
            with open(os.path.join(d, "train_log.csv")) as f:
                log = list(csv.DictReader(f))
            failed.append(sum(r["success"] != "true" for r in log))
            gaps.append((float(log[0]["mean_q_gap"]), float(log[-1]["mean_q_gap"])))
            sel = selections(d)
            outcome = lambda r: (r["failure_rate"], r["mean_iterations"])
            changed.append(sum(outcome(r) != outcome(sel[0]) for r in sel[1:]))
            if os.path.exists(os.path.join(d, "heldout.json")):
                held_dirs.append(d)
            if os.path.exists(os.path.join(d, "last-heldout.json")):
                lasts.append(failure(os.path.join(d, "last-heldout.json")))
        n = len(dirs)
        mean = lambda xs: sum(xs) / len(xs)
        held = [failure(os.path.join(d, "heldout.json")) for d in held_dirs]
        within = f"{within_bound(heldout_rule(out, s), held)} of {len(held)}" if held else "-"
        last_txt = (spread(lasts) + ("" if len(lasts) == n else f" ({len(lasts)} seeds)")) if lasts else "-"
        print(f"| {s} | {KINDS[kind]} | {n} | {mean(failed):.1f} ({', '.join(map(str, failed))}) | "
              f"{mean([g[0] for g in gaps]):.2f} / {mean([g[1] for g in gaps]):.2f} | "
              f"{mean(changed):.1f} ({', '.join(map(str, changed))}) | "
              f"{seeds_text(held_dirs, held) or '-'} | {within} | {last_txt} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
