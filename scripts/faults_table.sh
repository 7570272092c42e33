#!/usr/bin/env bash
# The runs behind docs/results.md, "Faults": for each task set, train BDQ (40 missions, seed 1),
# then evaluate Market and BDQ on 1000 missions (seed 1) without faults, with the auctioneer's
# failure, and with 5 %, 10 %, 20 % message loss. JSON results and the log go to $OUT; the
# Markdown table is printed by scripts/faults_table.py from those files.
# Usage: scripts/faults_table.sh OUT_DIR [SETS...]   (ROBOCLUSTER=path/to/binary to reuse one)
set -euo pipefail
OUT=${1:?usage: faults_table.sh OUT_DIR [SETS...]}
shift
SETS=${*:-1 2 3}
RC=${ROBOCLUSTER:-cargo run -q --release -p robocluster-trainer --}
mkdir -p "$OUT"
run() { echo "+ robocluster $*" | tee -a "$OUT/commands.log"; $RC "$@" | tee -a "$OUT/stdout.log"; }
for set in $SETS; do
  [ -f "$OUT/bdq-set$set/model.bpk" ] || [ -n "$(ls "$OUT/bdq-set$set"/model* 2>/dev/null)" ] ||
    run train --method bdq --set "$set" --missions 40 --seed 1 --out "$OUT/bdq-set$set"
  for method in market bdq; do
    model=()
    [ "$method" = bdq ] && model=(--model "$OUT/bdq-set$set")
    for f in none auctioneer comms=0.05 comms=0.1 comms=0.2; do
      run evaluate --method "$method" "${model[@]}" --set "$set" --missions 1000 --seed 1 \
        --faults "$f" --out "$OUT/$method-set$set-${f//=/}.json"
    done
  done
done
