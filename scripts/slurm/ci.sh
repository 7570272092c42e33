#!/usr/bin/env bash
# The Slurm check of scripts/test.sh (issue 16): on a single-node Slurm started here,
# `reproduce OPTIONS` as job arrays of 2 workers per stage must render the same REPORT.md and
# summary.json, byte for byte, as a single-process `reproduce OPTIONS`, after one array task
# is cancelled mid-run (scancel) and the chain resubmitted.
#
#   scripts/slurm/ci.sh BIN [WORKDIR]     # BIN: a robocluster binary
#
# OPTIONS: $RC_SLURM_OPTIONS, by default `--quick --sets 1` (the quick run's phases of set 1
# and the sweep: 39 of its 105 phases, every kind; the whole `--quick` takes about three times
# as long, which would push the test command past its 30-minute budget on two cores).
#
# Installs nothing (test.sh installs slurm-wlm and munge); stops the daemons it started.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=$(realpath "${1:?usage: $0 BIN [WORKDIR]}")
work=$(realpath -m "${2:-$(mktemp -d /tmp/rc-slurm.XXXXXX)}")
mkdir -p "$work"
cluster="$work/cluster"
trap '"$here/local_cluster.sh" stop "$cluster"' EXIT
"$here/local_cluster.sh" start "$cluster"
export SLURM_CONF="$cluster/etc/slurm.conf"

deadline=$((SECONDS + ${RC_SLURM_TIMEOUT:-1500}))
wait_until() { # what, command...
  local what=$1; shift
  until "$@"; do
    [ $SECONDS -lt $deadline ] || { echo "timed out waiting for $what" >&2; squeue >&2; return 1; }
    sleep 2
  done
}
queue_empty() { [ -z "$(squeue -h -o %i)" ]; }
records() { find "$work/array/phases" -name '*.json' 2>/dev/null | wc -l; }
read -r -a opts <<<"${RC_SLURM_OPTIONS:---quick --sets 1}"

echo "single process: reproduce ${opts[*]}"
"$bin" reproduce "${opts[@]}" --out "$work/single" >/dev/null

echo "job arrays of 2 workers; task 1 of stage 1 cancelled once 6 phases are recorded"
read -r s1 _ <<<"$("$here/submit.sh" --bin "$bin" --out "$work/array" --workers 2 -- "${opts[@]}")"
wait_until "6 phase records" bash -c "[ \$(find '$work/array/phases' -name '*.json' 2>/dev/null | wc -l) -ge 6 ]"
scancel "${s1}_1"
wait_until "the queue to drain after scancel" queue_empty
before=$(records)
echo "cancelled with $before phases recorded; resubmitting"
"$here/submit.sh" --bin "$bin" --out "$work/array" --workers 2 --wait -- "${opts[@]}" >/dev/null
after=$(records)

for f in REPORT.md summary.json; do
  cmp "$work/single/$f" "$work/array/$f" || { echo "$f differs between the single process and the arrays" >&2; exit 1; }
done
total=$("$bin" reproduce "${opts[@]}" --plan --out "$work/array" | wc -l)
[ "$after" -eq "$total" ] || { echo "$after records, the plan has $total phases" >&2; exit 1; }
echo "Slurm arrays: REPORT.md and summary.json identical to the single process ($before of $total phases recorded before the resubmission)"
