#!/usr/bin/env bash
# Multi-node DINO pretraining on SLURM: one task per GPU (docs/DISTRIBUTED.md).
#
#   sbatch scripts/slurm_dino.sbatch                       # recipes/dino_vits16_ego4d.toml
#   RECIPE=recipes/mae_vits16_ego4d.toml sbatch scripts/slurm_dino.sbatch
#   sbatch scripts/slurm_dino.sbatch --set run.max_steps=1000   # arguments go to `egossl train`
#
# egossl reads its rank, world size and local rank from SLURM_PROCID,
# SLURM_NTASKS and SLURM_LOCALID, and uses the first host of SLURM_NODELIST
# as the rendezvous (its TCPStore) on MASTER_PORT. The recipe's run folder
# decides resuming: a requeued or resubmitted job continues from the newest
# checkpoint. SLURM sends SIGTERM 5 minutes before the time limit (and on
# preemption); egossl saves a checkpoint then, and the job requeues itself
# until the run has its final checkpoint. Build first, on a login node:
# `./egossl recipe check "$RECIPE"` (bootstraps and builds target/release/egossl).
#SBATCH --job-name=egossl-dino
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=10
#SBATCH --time=24:00:00
#SBATCH --signal=TERM@300
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=logs/%x-%j.out
set -euo pipefail

RECIPE="${RECIPE:-recipes/dino_vits16_ego4d.toml}"
EGOSSL="${EGOSSL:-target/release/egossl}"
# Where the recipe's run lands: run.output_dir / run.name (override with RUN_DIR if the recipe moves it).
RUN_DIR="${RUN_DIR:-checkpoints/$(basename "$RECIPE" .toml)}"
export MASTER_PORT="${MASTER_PORT:-29500}"
# The loader's workers and torch's threads share the task's cores.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
# Progress lines every minute in the job log (there is no terminal).
export EGOSSL_PROGRESS_SECS="${EGOSSL_PROGRESS_SECS:-60}"

resume=()
if [ -f "$RUN_DIR/ckpt/latest.json" ]; then
  resume=(--resume "$RUN_DIR")
fi

srun --kill-on-bad-exit=1 "$EGOSSL" train "$RECIPE" "${resume[@]}" "$@"

if [ ! -f "$RUN_DIR/ckpt/final.json" ]; then
  echo "run not finished: requeueing job $SLURM_JOB_ID"
  scontrol requeue "$SLURM_JOB_ID"
fi
