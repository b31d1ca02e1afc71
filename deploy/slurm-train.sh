#!/usr/bin/env bash
# Data-parallel training on several GPU nodes: one task per GPU, launched by Slurm through PMIx.
#
#   sbatch --nodes=4 deploy/slurm-train.sh pose  --data /shared/tpp-dataset --out /shared/runs/pose --preset paper
#   sbatch --nodes=4 deploy/slurm-train.sh motion --data /shared/motions --init /shared/runs/pose --out /shared/runs/motion
#
# Every task runs the same `tpp train` command; rank 0 alone reads and writes --out (put it on
# the shared filesystem), every task reads the data, the text encoder and (stage 2) the
# stage-1 run at the same paths. The batch given by --batch-size is the global batch
# (--batch-per-rank N gives N per GPU); it must split evenly over the tasks.
#
# At the time limit or on preemption Slurm sends SIGTERM: every rank stops at the same step
# after one checkpoint and exits 130; `--requeue` runs the job again and it resumes from there
# (on as many nodes as it then gets, as long as the global batch still splits over them). A
# task that fails ends the job (its error names its rank) rather than leaving the others
# waiting. Check the PMI plugin with `srun --mpi=list`; Open MPI must be the one tpp was built
# against (build on the cluster with `module load openmpi`, or use a container with both).
#SBATCH --job-name=tpp-train
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=12
#SBATCH --mem=0
#SBATCH --time=2-00:00:00
#SBATCH --requeue
#SBATCH --signal=TERM@300
#SBATCH --output=tpp-train-%j.log
set -euo pipefail
stage="${1:?usage: slurm-train.sh pose|motion ARGS...}"
shift
: "${TPP:=tpp}"                        # the tpp binary, built with `--features wgpu` for GPUs
export BURN_DEVICE="${BURN_DEVICE:-wgpu}"
# Each rank takes the GPU of its local rank; with --gpus-per-task=1 that is the one Slurm bound.
exec srun --mpi=pmix --kill-on-bad-exit=1 "$TPP" train "$stage" "$@" --json
