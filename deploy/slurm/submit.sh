#!/usr/bin/env bash
# Submits the continual-learning study to Slurm: one job renders the data, a job array
# runs every (order, method, seed) in parallel (one array task each), a last job writes
# the report. A finished run is skipped and an unfinished one goes on from its last
# finished task (its checkpoint in partial/), so resubmitting resumes a study.
#
#   deploy/slurm/submit.sh PROFILE STUDY_DIR [SEEDS]
#   e.g. deploy/slurm/submit.sh paper /scratch/$USER/gatelight-paper
#
# Environment: GATELIGHT (the binary; default: gatelight on PATH), SBATCH_ARGS (extra
# sbatch options such as --partition or --account), CPUS (cores per run; default 4).
set -euo pipefail

profile=${1:?usage: submit.sh PROFILE STUDY_DIR [SEEDS]}
dir=${2:?usage: submit.sh PROFILE STUDY_DIR [SEEDS]}
gatelight=${GATELIGHT:-gatelight}
cpus=${CPUS:-4}
here=$(cd "$(dirname "$0")" && pwd)
if [[ -n ${3:-} ]]; then
  seeds=$3
else
  # The profile's seed count (shipped profiles by name, or a TOML file).
  case $profile in
    ci) seeds=1 ;; lite) seeds=2 ;; paper) seeds=5 ;;
    *) seeds=$(sed -n 's/^seeds *= *\([0-9]*\).*/\1/p' "$profile") ;;
  esac
fi
runs=$("$here/runs.sh" "$seeds" | wc -l)
mkdir -p "$dir/slurm"
# shellcheck disable=SC2086
prepare=$(sbatch --parsable $SBATCH_ARGS --job-name=gl-prepare --cpus-per-task="$cpus" \
  --output="$dir/slurm/prepare-%j.out" \
  --wrap="$gatelight experiment prepare --profile $profile --out $dir")
# shellcheck disable=SC2086
array=$(sbatch --parsable $SBATCH_ARGS --job-name=gl-run --cpus-per-task="$cpus" \
  --dependency=afterok:"$prepare" --array=0-$((runs - 1)) \
  --output="$dir/slurm/run-%A_%a.out" \
  --export=ALL,GATELIGHT="$gatelight",PROFILE="$profile",STUDY="$dir",SEEDS="$seeds",RUNS_SH="$here/runs.sh" \
  "$here/run.sbatch")
# shellcheck disable=SC2086
report=$(sbatch --parsable $SBATCH_ARGS --job-name=gl-report --cpus-per-task=1 \
  --dependency=afterany:"$array" --output="$dir/slurm/report-%j.out" \
  --wrap="$gatelight experiment report $dir")
echo "prepare $prepare, $runs runs in array $array, report $report -> $dir"
