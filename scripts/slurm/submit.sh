#!/usr/bin/env bash
# Submit `robocluster reproduce` to Slurm: stages 1, 2, 3 as job arrays of WORKERS tasks,
# chained with --dependency=afterok, then one job that renders REPORT.md from the records
# (a plain `reproduce`, which computes nothing that is done). docs/scale.md has the recipe.
#
#   scripts/slurm/submit.sh --out DIR [--workers N] [--cpus-per-task C] [--bin PATH]
#                           [--partition P] [--wait] [-- REPRODUCE_OPTIONS...]
#
# e.g. scripts/slurm/submit.sh --out /shared/rc --workers 16 -- --train-seeds 10
# Re-submitting after a failure or a cancellation recomputes only the phases not recorded.
# Prints the four job ids. --wait blocks until the render job ends (its exit code is ours).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
out="" workers=2 cpus=1 bin="" partition="" wait=0
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out=$2; shift ;;
    --workers) workers=$2; shift ;;
    --cpus-per-task) cpus=$2; shift ;;
    --bin) bin=$2; shift ;;
    --partition) partition=$2; shift ;;
    --wait) wait=1 ;;
    --) shift; break ;;
    *) echo "submit.sh: unknown option $1 (see the header of $0)" >&2; exit 2 ;;
  esac
  shift
done
[ -n "$out" ] || { echo "submit.sh: --out DIR is required" >&2; exit 2; }
[[ "$workers" =~ ^[1-9][0-9]*$ ]] || { echo "submit.sh: --workers must be a positive count" >&2; exit 2; }
[[ "$cpus" =~ ^[1-9][0-9]*$ ]] || { echo "submit.sh: --cpus-per-task must be a positive count" >&2; exit 2; }
bin=${bin:-$(cd "$here/../.." && pwd)/target/release/robocluster}
[ -x "$bin" ] || { echo "submit.sh: no robocluster binary at $bin (cargo build --release, or --bin)" >&2; exit 2; }
mkdir -p "$out/slurm-logs"
out=$(cd "$out" && pwd)
# The options must make a valid plan before anything is queued.
"$bin" reproduce "$@" --out "$out" --plan >/dev/null

common=(--parsable --cpus-per-task="$cpus" --chdir="$out")
[ -n "$partition" ] && common+=(--partition="$partition")
export RC_BIN="$bin" RC_OUT="$out" RC_ARGS="$*"
dep=()
ids=()
for stage in 1 2 3; do
  id=$(RC_STAGE=$stage sbatch "${common[@]}" "${dep[@]}" --array=0-$((workers - 1)) \
    --job-name="rc-stage$stage" --output="$out/slurm-logs/stage$stage-%a.log" \
    --export=ALL,RC_STAGE=$stage "$here/reproduce.sbatch")
  ids+=("$id")
  dep=(--dependency=afterok:"$id" --kill-on-invalid-dep=yes)
done
render=(sbatch "${common[@]}" "${dep[@]}" --job-name=rc-report --output="$out/slurm-logs/report.log"
  --wrap "RAYON_NUM_THREADS=$cpus exec '$bin' reproduce $* --out '$out'")
[ "$wait" -eq 1 ] && render+=(--wait)
id=$("${render[@]}")
ids+=("$id")
echo "${ids[*]}"
