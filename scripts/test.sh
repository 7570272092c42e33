#!/usr/bin/env bash
# robocluster's one test command: installs what is missing, then runs every check.
#   scripts/test.sh            # everything (what CI runs)
# Each step prints a header; the first failure stops the run with its name.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n\033[1m==> %s\033[0m\n' "$*"; }
fail() { printf '\n\033[31mFAILED: %s\033[0m\n' "$*" >&2; exit 1; }
# Each step's wall time, printed as a table at the end (where CI's minutes go).
timings=()
run() {
  local name=$1 t0=$SECONDS; shift; step "$name"
  "$@" || fail "$name ($*)"
  timings+=("$(printf '%5d s  %s' $((SECONDS - t0)) "$name")")
}

sudo_if_needed() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

# --- 1. What the checks need -------------------------------------------------------------
step "toolchain: rust targets and components"
installed_targets=$(rustup target list --installed)
for t in aarch64-unknown-linux-gnu aarch64-unknown-none; do
  grep -qx "$t" <<<"$installed_targets" || rustup target add "$t" || fail "rustup target add $t"
done
for c in rustfmt clippy; do
  rustup component list --installed | grep -q "^$c" || rustup component add "$c" || fail "rustup component add $c"
done

step "toolchain: aarch64 cross gcc and qemu-user (Debian packages)"
if ! command -v aarch64-linux-gnu-gcc >/dev/null || ! command -v qemu-aarch64 >/dev/null \
   || [ ! -d /usr/aarch64-linux-gnu/lib ]; then
  export DEBIAN_FRONTEND=noninteractive
  sudo_if_needed apt-get update -qq || fail "apt-get update"
  sudo_if_needed apt-get install -y -qq gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user \
    >/dev/null || fail "apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user"
fi
aarch64-linux-gnu-gcc --version | head -1
qemu-aarch64 --version | head -1

# --- Disk: a cold run's target directories (target/ and fuzz/target/) peak at about 2.7 GB,
# measured (docs/PERFORMANCE.md, "The test run's disk"). Below 4 GiB free, say so now: a full
# disk otherwise shows up minutes later as a linker's "No space left on device".
target_dir=${CARGO_TARGET_DIR:-target}
mkdir -p "$target_dir"
free_mb=$(df -Pm "$target_dir" | awk 'NR == 2 { print $4 }')
step "disk: ${free_mb} MB free where $target_dir is"
if [ "${free_mb:-0}" -lt 4096 ]; then
  printf '\033[33mwarning: only %s MB free on the filesystem of %s; a cold run needs about 2.7 GB (docs/PERFORMANCE.md, "The test run'"'"'s disk")\033[0m\n' \
    "$free_mb" "$target_dir" >&2
fi

export CARGO_TERM_COLOR=${CARGO_TERM_COLOR:-never}
# No incremental caches: a fresh clone's run never reuses them, and they were the largest
# part of the target directory (docs/PERFORMANCE.md, "The test run's disk").
export CARGO_INCREMENTAL=${CARGO_INCREMENTAL:-0}
# Keep property tests to a size two cores finish quickly; override for longer runs.
export PROPTEST_CASES=${PROPTEST_CASES:-64}

# --- 2. Style and lints -------------------------------------------------------------------
run "cargo fmt --check" cargo fmt --all -- --check
run "cargo clippy (all targets, -D warnings)" cargo clippy --workspace --all-targets -- -D warnings

# --- 3. Host tests ------------------------------------------------------------------------
run "cargo test --workspace (host, x86-64)" cargo test --workspace

# --- 3b. The x86-64 VNNI kernel (firmware/src/simd.rs), on a CPU that has AVX-VNNI --------
# Only the firmware crate, with the native flags in its own target dir (the workspace's
# artifacts are not rebuilt); its tests compare the VNNI kernel with the portable one.
if grep -qw avx_vnni /proc/cpuinfo 2>/dev/null; then
  run "cargo test -p robocluster-firmware, -C target-cpu=native (AVX-VNNI kernel)" \
    env RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}/native" \
    cargo test -p robocluster-firmware
else
  step "no AVX-VNNI on this CPU: the VNNI kernel's tests are skipped"
fi

# --- 4. The no_std proof: no std exists for aarch64-unknown-none ---------------------------
run "cargo build --target aarch64-unknown-none (shared, firmware)" \
  cargo build -p robocluster-shared -p robocluster-firmware --target aarch64-unknown-none

# --- 5. The no_std crates' unit tests executed on aarch64 under qemu-user ------------------
run "cargo test --target aarch64-unknown-linux-gnu under qemu-user (shared, firmware)" \
  cargo test -p robocluster-shared -p robocluster-firmware --target aarch64-unknown-linux-gnu

# --- 5b. The bare-metal image on an emulated Cortex-A57 (installs qemu-system-arm if missing) --
run "bare-metal image under qemu-system-aarch64 (scripts/image.sh)" scripts/image.sh

# --- 5c. Unused dependencies (cargo-machete, installed from crates.io when missing) ---------
if ! command -v cargo-machete >/dev/null; then
  step "installing cargo-machete"
  # 0.9: 0.10 needs a newer rustc than the toolchain here (Path::is_empty)
  cargo install --locked cargo-machete --version "^0.9" || fail "cargo install cargo-machete"
fi
run "cargo machete: no crate declares a dependency it does not use (workspace, fuzz, image)" \
  cargo machete

# --- 6. Fuzzing, bounded: every target for a short time from its seeds and regressions ---
run "fuzz, ${FUZZ_SECONDS:-15} s per target (scripts/fuzz.sh)" scripts/fuzz.sh "${FUZZ_SECONDS:-15}"

# --- 7. The Gymnasium environment (host-trainer/gym, issue 20): wheel, venv, Python tests -----
# Self-contained: a venv in the target directory with maturin, gymnasium, numpy and pytest from
# PyPI; the wheel built with the workspace's dev profile in the same target directory (the
# cheaper of the two ways measured, docs/PERFORMANCE.md "The Gymnasium environment"); then
# host-trainer/gym/tests (check_env, the CLI's own rows from Python bit for bit, determinism,
# the vector env against N single envs, bad inputs).
gym_step() {
  local target=${CARGO_TARGET_DIR:-target} venv
  venv="$target/gym-venv"
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv" || return 1
  "$venv/bin/python" -m pip install -q --disable-pip-version-check \
    "maturin>=1.9,<2" "gymnasium>=1.0,<2" "numpy>=1.21" pytest || return 1
  # The bindings (feature python) are cfg'd out of step 2's workspace clippy: lint them here.
  cargo clippy -q -p robocluster-gym --features python --all-targets -- -D warnings || return 1
  # The CLI whose rows the env must reproduce: step 3 built it (host-trainer's integration tests).
  [ -x "$target/debug/robocluster" ] || { echo "no $target/debug/robocluster (step 3 builds it)"; return 1; }
  rm -rf "$target/gym-wheels"
  "$venv/bin/maturin" build -q --profile dev -m host-trainer/gym/Cargo.toml \
    -i "$venv/bin/python" -o "$target/gym-wheels" || return 1
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps \
    "$target"/gym-wheels/robocluster-*.whl || return 1
  ROBOCLUSTER_BIN="$target/debug/robocluster" "$venv/bin/python" -m pytest -q -p no:cacheprovider \
    host-trainer/gym/tests
}
run "gym: wheel, venv, check_env, the CLI's rows from Python (host-trainer/gym)" gym_step

# --- 8. `reproduce` as Slurm job arrays (issue 16): a single-node Slurm on this host ----------
# Debian's slurm-wlm and munge, installed when missing; scripts/slurm/ci.sh starts munged,
# slurmctld and slurmd in a temporary directory, runs `reproduce --quick` once in one process
# and once as arrays of 2 workers per stage (one task cancelled mid-run, the chain
# resubmitted), compares REPORT.md and summary.json byte for byte, and stops the daemons.
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  sudo_if_needed apt-get update -qq || fail "apt-get update"
  sudo_if_needed apt-get install -y -qq slurm-wlm munge >/dev/null \
    || fail "apt-get install slurm-wlm munge"
fi
run "reproduce --quick as Slurm job arrays = one process, byte for byte (scripts/slurm/ci.sh)" \
  scripts/slurm/ci.sh "${CARGO_TARGET_DIR:-target}/debug/robocluster"

printf '\n\033[1m==> wall time per step\033[0m\n'
printf '%s\n' "${timings[@]}"
printf '%5d s  in all\n' "$SECONDS"
printf '%s MB in %s and fuzz/target at the end\n' \
  "$(du -smc "$target_dir" fuzz/target 2>/dev/null | awk 'END { print $1 }')" "$target_dir"
printf '\n\033[32mall checks passed\033[0m\n'
