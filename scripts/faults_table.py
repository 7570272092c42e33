#!/usr/bin/env python3
"""Print the Markdown table of docs/results.md, "Faults", from the JSON files that
scripts/faults_table.sh wrote (no number is typed in by hand)."""
import json
import sys
from pathlib import Path

out = Path(sys.argv[1])
sets = sys.argv[2:] or ["1", "2", "3"]
cols = [("none", "no fault"), ("auctioneer", "auctioneer failure"),
        ("comms0.05", "5 % loss"), ("comms0.1", "10 % loss"), ("comms0.2", "20 % loss")]
print("| method | set | " + " | ".join(c[1] for c in cols) + " |")
print("|---|---|" + "---|" * len(cols))
for s in sets:
    for method, name in [("market", "Market"), ("bdq", "BDQ")]:
        cells = []
        for key, _ in cols:
            p = out / f"{method}-set{s}-{key}.json"
            if not p.exists():
                cells.append("—")
                continue
            sm = json.loads(p.read_text())["summary"]
            lo, hi = sm["failure_rate_ci95"]
            cells.append(f"{100 * sm['failure_rate']:.1f} % ({100 * lo:.1f}-{100 * hi:.1f})")
        print(f"| {name} | {s} | " + " | ".join(cells) + " |")
print()
print("| method | set | failovers (from a copy / to Market) | failure rate among them | "
      "backup auctions per mission | tasks + worker jobs lost | transfers (rejected) |")
print("|---|---|---|---|---|---|---|")
for s in sets:
    for method, name in [("market", "Market"), ("bdq", "BDQ")]:
        p = out / f"{method}-set{s}-auctioneer.json"
        if not p.exists():
            continue
        f = json.loads(p.read_text())["summary"]["faults"]
        print(f"| {name} | {s} | {f['failovers']} ({f['takeovers_from_copy']} / "
              f"{f['takeovers_to_market']}) | {100 * f['failure_rate_with_failover']:.1f} % | "
              f"{f['mean_backup_auctions']:.1f} | {f['mean_tasks_lost']:.2f} + "
              f"{f['mean_worker_jobs_lost']:.2f} | {f['transfers']} ({f['transfers_rejected']}) |")
print()
print("| method | set | loss | bids lost per mission | offers lost per mission | mean iterations (successful) |")
print("|---|---|---|---|---|---|")
for s in sets:
    for method, name in [("market", "Market"), ("bdq", "BDQ")]:
        for key in ["none", "comms0.05", "comms0.1", "comms0.2"]:
            p = out / f"{method}-set{s}-{key}.json"
            if not p.exists():
                continue
            sm = json.loads(p.read_text())["summary"]
            f = sm.get("faults") or {"mean_bids_lost": 0.0, "mean_offers_lost": 0.0}
            loss = "0" if key == "none" else key[5:]
            print(f"| {name} | {s} | {loss} | {f['mean_bids_lost']:.1f} | "
                  f"{f['mean_offers_lost']:.1f} | {sm['mean_iterations']:.1f} |")
