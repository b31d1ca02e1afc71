#!/usr/bin/env bash
# A Slurm job array that builds a TPP dataset in N parts, one per array task, then merges them.
#
#   sbatch --array=0-63 deploy/slurm-array.sh /shared/images /shared/captions.csv /shared/tpp-out
#   # when every task has finished:
#   tpp merge /shared/tpp-out/part-* --out /shared/tpp-dataset
#
# Each task builds the rows whose key hashes to its index (`--part auto` reads SLURM_ARRAY_TASK_ID,
# SLURM_ARRAY_TASK_MIN and SLURM_ARRAY_TASK_COUNT) into its own folder on the shared filesystem.
# A task that is pre-empted or killed resumes from its last shard when requeued: run the same
# command again (`--requeue` below does it for node failures).
#SBATCH --job-name=tpp-build
#SBATCH --cpus-per-task=16
#SBATCH --mem=16G
#SBATCH --time=2-00:00:00
#SBATCH --requeue
#SBATCH --output=tpp-build-%A_%a.log
set -euo pipefail
images="$1"
captions="$2"
out_root="$3"
: "${TPP:=tpp}"                       # path to the tpp binary
: "${TPP_DETECTOR:?set TPP_DETECTOR to your detector manifest (see manifests/README.md)}"
: "${TPP_LIFTER:?set TPP_LIFTER to your lifter manifest}"
index=$(( SLURM_ARRAY_TASK_ID - ${SLURM_ARRAY_TASK_MIN:-0} ))
exec "$TPP" build \
  --images "$images" --captions "$captions" \
  --out "$out_root/part-$(printf %05d "$index")" \
  --detector "$TPP_DETECTOR" --lifter "$TPP_LIFTER" \
  --part auto --threads "${SLURM_CPUS_PER_TASK:-0}" --json
