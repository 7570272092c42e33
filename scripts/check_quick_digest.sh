#!/usr/bin/env bash
# Behaviour check of refactors: `reproduce --quick` must write the same summary.json, byte for
# byte (it holds no wall time: those are in timing.json). Its SHA-256 is committed in
# scripts/quick_digest.sha256.
#
#   scripts/check_quick_digest.sh            # build, run reproduce --quick, compare
#   scripts/check_quick_digest.sh --retake   # same run, then record its digest (after a change
#                                            # of the model's behaviour that is meant)
#   scripts/check_quick_digest.sh --dir D    # compare an existing run's D/summary.json
#
# Environment: CARGO_TARGET_DIR (default target/), QUICK_OUT (default a fresh temp dir).
#
# The digest is of one kind of machine: the trainings in `reproduce --quick` run gemm's kernels,
# which gemm picks at run time (AVX-512 where the CPU has it, since burn's `x86-v4` feature;
# AVX2/FMA otherwise), and kernels of different widths sum in different orders. The committed
# digest was taken on an x86-64 machine with AVX-512; on one without, compare two runs of
# the same machine (`--dir`) before and after a refactor instead.
set -euo pipefail
cd "$(dirname "$0")/.."
digest_file=scripts/quick_digest.sha256
retake=0
dir=""
while [ $# -gt 0 ]; do
  case "$1" in
    --retake) retake=1 ;;
    --dir) shift; dir=${1:?--dir needs a directory} ;;
    *) echo "usage: $0 [--retake] [--dir DIR]" >&2; exit 2 ;;
  esac
  shift
done

if [ -z "$dir" ]; then
  cargo build --release -q -p robocluster-trainer --bin robocluster
  bin="${CARGO_TARGET_DIR:-target}/release/robocluster"
  dir=${QUICK_OUT:-$(mktemp -d /tmp/quick-digest.XXXXXX)}
  "$bin" reproduce --quick --out "$dir" >/dev/null
fi
summary="$dir/summary.json"
[ -f "$summary" ] || { echo "no $summary" >&2; exit 1; }

digest=$(sha256sum "$summary" | cut -d' ' -f1)

if [ "$retake" -eq 1 ]; then
  printf '%s  reproduce --quick --seed 0, summary.json without wall times\n' "$digest" >"$digest_file"
  echo "recorded $digest in $digest_file"
  exit 0
fi
expected=$(cut -d' ' -f1 "$digest_file")
if [ "$digest" = "$expected" ]; then
  echo "same summary.json: $digest ($summary)"
else
  echo "DIFFERENT summary.json: $digest, expected $expected ($summary)" >&2
  exit 1
fi
