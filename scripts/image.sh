#!/usr/bin/env bash
# robocluster's bare-metal check (docs/firmware.md, "The bare-metal image"): builds the
# auctioneer's aarch64-unknown-none image (firmware/image), boots it on QEMU's virt board
# with a Cortex-A57 under a timeout, and checks that
#   1. it exits with status 0 (semihosting; a panic or an exception exits with 101), and
#   2. its output, less its `# measured` lines, is byte for byte the std harness's output on
#      the host for the same fixtures (the decisions, every Q-value and the three digests).
# Then prints the measured lines (PMU counts, stack) and the ELF's section sizes.
#
#   scripts/image.sh            # from anywhere in the repository
#   IMAGE_TIMEOUT=600 scripts/image.sh
#
# Installs qemu-system-aarch64 (Debian's qemu-system-arm) when it is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
say() { printf '==> %s\n' "$*"; }
die() { printf '\nIMAGE FAILED: %s\n' "$*" >&2; exit 1; }
sudo_if_needed() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

if ! command -v qemu-system-aarch64 >/dev/null; then
  say "installing qemu-system-arm (Debian)"
  export DEBIAN_FRONTEND=noninteractive
  sudo_if_needed apt-get update -qq || die "apt-get update"
  sudo_if_needed apt-get install -y -qq qemu-system-arm >/dev/null || die "apt-get install qemu-system-arm"
fi
qemu-system-aarch64 --version | head -1

target_dir=${CARGO_TARGET_DIR:-$root/target}
case $target_dir in /*) ;; *) target_dir=$root/$target_dir ;; esac
export CARGO_TARGET_DIR=$target_dir
data=$root/firmware/tests/data
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

say "the host's report (std harness, x86-64)"
cargo build -q -p robocluster-firmware --features harness || die "cargo build harness"
harness=$target_dir/debug/robocluster-harness
{
  "$harness" "$data/tiny16.rcq8" "$data/tiny_states.txt"
  "$harness" --mission "$data/tiny16.rcq8" 1
  "$harness" "$data/demo.rcq8" "$data/demo_states.txt"
} >"$work/host.txt" || die "harness"

say "building the image (firmware/image, aarch64-unknown-none, release)"
(cd firmware/image && cargo build -q --release --locked) || die "cargo build firmware/image"
elf=$target_dir/aarch64-unknown-none/release/robocluster-image

say "booting it: qemu-system-aarch64 -M virt -cpu cortex-a57 -icount shift=0"
set +e
timeout "${IMAGE_TIMEOUT:-300}" qemu-system-aarch64 -M virt -cpu cortex-a57 -m 128M -nographic \
  -monitor none -serial none -semihosting -icount shift=0 -kernel "$elf" \
  >"$work/image.txt" 2>"$work/image.err"
status=$?
set -e
cat "$work/image.err" >&2
[ "$status" -eq 124 ] && die "the image did not exit within ${IMAGE_TIMEOUT:-300} s"
[ "$status" -eq 0 ] || die "the image exited with status $status"
grep -v '^# measured' "$work/image.txt" >"$work/image-report.txt" || true
if ! cmp -s "$work/host.txt" "$work/image-report.txt"; then
  diff "$work/host.txt" "$work/image-report.txt" | head -20 >&2
  die "the image's report differs from the host's"
fi
say "the image's report equals the host's, byte for byte; digests:"
grep '^digest' "$work/image.txt"
grep '^# measured' "$work/image.txt"
say "ELF sections (aarch64-linux-gnu-size -A)"
aarch64-linux-gnu-size -A "$elf" | grep -E '^\.(init|text|rodata|got|data|bss|stack) '
