#!/usr/bin/env bash
# robocluster's fuzzing run (docs/fuzzing.md): builds the libFuzzer targets of fuzz/ once,
# then runs each for SECONDS_PER_TARGET seconds, from the committed seeds and regressions.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET]     # default 20; from anywhere in the repository
#   FUZZ_TARGETS="auction_book" scripts/fuzz.sh 60     # a subset
#   FUZZ_TRAINER=1 scripts/fuzz.sh                       # also the trainer's parsers (learner
#                                                        # files, manifests): builds burn too
#
# Installs what is missing: the nightly toolchain (rustup) and cargo-fuzz (crates.io).
# Prints one summary line per target (executions, coverage, corpus) and exits non-zero,
# naming the target and the crashing input, if any target crashed (a panic, a failed
# invariant, a sanitizer report, a timeout of 10 s on one input, or an out-of-memory).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

secs=${1:-20}
if ! [[ $secs =~ ^[0-9]+$ ]] || [ "$secs" -lt 1 ]; then
  echo "usage: scripts/fuzz.sh [SECONDS_PER_TARGET]   (a positive integer; got '$secs')" >&2
  exit 2
fi
# The trainer's targets link burn (its nightly AddressSanitizer build takes minutes on two
# cores): built and run with FUZZ_TRAINER=1 (feature `trainer` of fuzz/), not by default.
if [ "${FUZZ_TRAINER:-0}" = 1 ]; then
  default_targets="weight_file auction_book mission_settings learner_file manifest"
  features=(--features trainer)
else
  default_targets="weight_file auction_book mission_settings"
  features=()
fi
read -r -a targets <<<"${FUZZ_TARGETS:-$default_targets}"

say() { printf '==> %s\n' "$*"; }
die() { printf '\nFUZZ FAILED: %s\n' "$*" >&2; exit 1; }

# --- What the build needs ------------------------------------------------------------------
if ! rustup run nightly rustc --version >/dev/null 2>&1; then
  say "installing the nightly toolchain"
  rustup toolchain install nightly --profile minimal || die "rustup toolchain install nightly"
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
  say "installing cargo-fuzz (cargo install cargo-fuzz --locked)"
  cargo install cargo-fuzz --locked || die "cargo install cargo-fuzz --locked"
fi
if ! command -v c++ >/dev/null 2>&1; then
  # libfuzzer-sys compiles libFuzzer (C++).
  say "installing a C++ compiler (Debian g++)"
  sudo_if_needed() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }
  export DEBIAN_FRONTEND=noninteractive
  { sudo_if_needed apt-get update -qq && sudo_if_needed apt-get install -y -qq g++ >/dev/null; } \
    || die "no C++ compiler (c++) and apt-get install g++ failed"
fi
say "$(rustup run nightly rustc --version), $(cargo +nightly fuzz --version)"

# --- Build once: every target then runs the same binaries ----------------------------------
# cargo-fuzz's defaults, spelled out: optimized, debug assertions and overflow checks on,
# AddressSanitizer, libFuzzer's coverage and compare tracing.
cd "$root/fuzz"
# The fuzz crate keeps its own target directory (its binaries are looked up there).
unset CARGO_TARGET_DIR
say "building the fuzz targets (cargo +nightly fuzz build -O -a)"
start_build=$(date +%s)
cargo +nightly fuzz build -O -a "${features[@]}" || die "cargo +nightly fuzz build failed"
say "built in $(( $(date +%s) - start_build )) s"
host=$(rustc +nightly -vV | sed -n 's/^host: //p')
# Where cargo put them: fuzz/target unless CARGO_TARGET_DIR (or a config) says otherwise.
target_dir=$(cargo +nightly metadata --format-version 1 --no-deps \
  | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')
[ -n "$target_dir" ] || target_dir="$root/fuzz/target"
bindir="$target_dir/$host/release"
logdir="$target_dir/fuzz-logs"
mkdir -p "$logdir"

# --- Run -----------------------------------------------------------------------------------
summary=()
failed=()
for t in "${targets[@]}"; do
  bin="$bindir/$t"
  [ -x "$bin" ] || die "no fuzz target '$t' (built: $(ls "$bindir" 2>/dev/null | tr '\n' ' '))"
  mkdir -p "corpus/$t" "artifacts/$t"
  # The first directory is the working corpus libFuzzer adds to (gitignored); the committed
  # seeds and regressions are read only.
  dirs=("corpus/$t")
  for d in "seeds/$t" "regressions/$t"; do [ -d "$d" ] && dirs+=("$d"); done
  log="$logdir/$t.log"
  marker="$logdir/$t.start"
  touch "$marker"
  say "fuzzing $t for $secs s (${dirs[*]}; log $log)"
  set +e
  ASAN_OPTIONS="${ASAN_OPTIONS:+$ASAN_OPTIONS:}detect_odr_violation=0" \
    "$bin" -artifact_prefix="artifacts/$t/" -max_total_time="$secs" -timeout=10 \
    -rss_limit_mb=2048 -max_len=8192 -print_final_stats=1 "${dirs[@]}" >"$log" 2>&1
  rc=$?
  set -e
  runs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
  rss=$(sed -n 's/^stat::peak_rss_mb: *//p' "$log" | tail -1)
  status=$(grep -E '^#[0-9]+[[:space:]]' "$log" | tail -1 || true)
  cov=$(sed -n 's/.* cov: \([0-9]*\).*/\1/p' <<<"$status")
  ft=$(sed -n 's/.* ft: \([0-9]*\).*/\1/p' <<<"$status")
  corp=$(sed -n 's/.* corp: \([^ ]*\).*/\1/p' <<<"$status")
  secs_done=$(sed -n 's/^Done [0-9]* runs in \([0-9]*\) second.*/\1/p' "$log" | tail -1)
  crashes=$(find "artifacts/$t" -maxdepth 1 -type f -newer "$marker" | sort)
  # libFuzzer exits 72 when interrupted (SIGINT/SIGTERM): not a finding, but not a full run.
  verdict=ok
  if [ "$rc" -eq 72 ] && grep -q 'run interrupted' "$log"; then verdict=STOPPED
  elif [ "$rc" -ne 0 ]; then verdict=CRASH; fi
  line=$(printf '%-17s %-7s runs %-10s in %4s s  cov %-5s ft %-6s corpus %-12s rss %s MB' \
    "$t" "$verdict" "${runs:-?}" "${secs_done:-?}" "${cov:-?}" "${ft:-?}" "${corp:-?}" "${rss:-?}")
  summary+=("$line")
  if [ "$verdict" = STOPPED ]; then
    failed+=("$t(interrupted)")
    echo "---- $t was interrupted (a signal) after ${runs:-?} runs; no crash found" >&2
  elif [ "$rc" -ne 0 ]; then
    failed+=("$t")
    echo "---- $t exited with $rc; the end of its log:" >&2
    grep -E -A3 'panicked at|ERROR: (libFuzzer|AddressSanitizer)|SUMMARY:' "$log" | head -20 >&2 || true
    for c in $crashes; do
      echo "---- crashing input: fuzz/$c" >&2
      echo "     reproduce: (cd fuzz && cargo +nightly fuzz run $t $c)" >&2
    done
  fi
done

echo
echo "fuzz summary ($secs s per target):"
printf '  %s\n' "${summary[@]}"
if [ "${#failed[@]}" -gt 0 ]; then
  die "target(s) crashed or were interrupted: ${failed[*]}; inputs in fuzz/artifacts/<target>/, logs in $logdir/ (docs/fuzzing.md: what to do with a crash)"
fi
echo "no crashes"
