#!/usr/bin/env bash
# Lists the study's runs, one `ORDER METHOD SEED` per line: Offline once per seed (it
# learns every task at once; both orders share its file), the other methods per order.
#   deploy/slurm/runs.sh SEEDS
set -euo pipefail
seeds=${1:?usage: runs.sh SEEDS}
for ((s = 0; s < seeds; s++)); do
  echo "b2d offline $s"
  for order in b2d d2b; do
    for method in naive predkd featkd er der derpp; do
      echo "$order $method $s"
    done
  done
done
