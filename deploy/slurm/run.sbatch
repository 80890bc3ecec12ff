#!/usr/bin/env bash
# One array task of deploy/slurm/submit.sh: the run with index SLURM_ARRAY_TASK_ID in
# the list of deploy/slurm/runs.sh (sbatch runs a copy of this script, so submit.sh
# passes the list's path as RUNS_SH).
#SBATCH --time=24:00:00
#SBATCH --mem=4G
set -euo pipefail

read -r order method seed < <("$RUNS_SH" "$SEEDS" | sed -n "$((SLURM_ARRAY_TASK_ID + 1))p")
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
exec "$GATELIGHT" experiment run --profile "$PROFILE" --out "$STUDY" \
  --order "$order" --method "$method" --seed "$seed"
