#!/usr/bin/env bash
# One stage of `robocluster reproduce` as a Slurm job array: array task K of N computes the
# phases of stage $STAGE that fall to worker K/N, writing each phase's record atomically into
# the shared output directory. scripts/slurm/submit.sh submits the three stages chained with
# --dependency=afterok and a last job that renders the report.
#
# Environment (exported by submit.sh): RC_BIN (the robocluster binary), RC_OUT (the shared
# output directory), RC_STAGE (1, 2 or 3), RC_ARGS (reproduce's options, e.g. "--quick").
#SBATCH --job-name=rc-reproduce
#SBATCH --kill-on-invalid-dep=yes
set -euo pipefail
: "${RC_BIN:?}" "${RC_OUT:?}" "${RC_STAGE:?}"
# rayon sizes its pool from RAYON_NUM_THREADS: the CPUs Slurm gave this task.
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
worker="${SLURM_ARRAY_TASK_ID:-0}/${SLURM_ARRAY_TASK_COUNT:-1}"
echo "stage $RC_STAGE, worker $worker, $RAYON_NUM_THREADS threads, on $(hostname)"
# shellcheck disable=SC2086 # RC_ARGS is a list of options
exec "$RC_BIN" reproduce $RC_ARGS --out "$RC_OUT" --stage "$RC_STAGE" --worker "$worker"
