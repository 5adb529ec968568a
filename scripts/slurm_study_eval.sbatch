#!/usr/bin/env bash
# A study's eval grid on SLURM: a job array whose every task is one worker
# of `egossl study STUDY --only eval` on the same study folder (a shared file
# system), then the report as a job that starts when the whole array has
# succeeded (docs/STUDY.md, "Workers"; docs/DISTRIBUTED.md).
#
#   STUDY=recipes/study_ego4d.toml sbatch --array=0-15 scripts/slurm_study_eval.sbatch
#   sbatch --dependency=afterok:<array job id> --wrap "target/release/egossl study recipes/study_ego4d.toml --only report"
#
# or both at once: `STUDY=... scripts/slurm_study_eval.sbatch --submit 16 [SBATCH OPTIONS]`.
# Workers divide the grid by claiming cells (an exclusive-create claim file
# with a heartbeat); a worker killed, preempted or requeued loses only the
# cell it was in, which the next worker takes over once its claim is older
# than the lease (EGOSSL_LEASE_SECS, default 600 s; at once on the same
# host). Every worker ends with the same eval/results.json. Pretrain first
# (`--only pretrain`, e.g. scripts/slurm_dino.sbatch); a worker uses the GPU
# it is given for encoder forwards (study.device = "auto") and one rollout
# thread per CPU SLURM gives the task (SLURM_CPUS_PER_TASK). Edit only the
# partition and time below, or pass them to sbatch. Build first, on a login
# node: `./egossl study "$STUDY" --plan` (bootstraps, builds, and prints the
# grid's cost per worker).
#SBATCH --job-name=egossl-study-eval
#SBATCH --array=0-7
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=8
#SBATCH --gpus-per-task=1
#SBATCH --time=12:00:00
#SBATCH --signal=TERM@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=logs/%x-%A_%a.out
set -euo pipefail

STUDY="${STUDY:-recipes/study_ego4d.toml}"
EGOSSL="${EGOSSL:-target/release/egossl}"
# A claim outlives its last heartbeat by this much before another worker takes the cell over.
export EGOSSL_LEASE_SECS="${EGOSSL_LEASE_SECS:-600}"
# Progress lines every minute in the job log (there is no terminal).
export EGOSSL_PROGRESS_SECS="${EGOSSL_PROGRESS_SECS:-60}"

if [ "${1:-}" = "--submit" ]; then
  workers="${2:?--submit N [SBATCH OPTIONS]: the number of workers}"
  # Options after N go to both jobs, e.g. --partition=gpu --time=4:00:00 --gpus-per-task=0.
  shift 2
  mkdir -p logs
  array=$(sbatch --parsable --array="0-$((workers - 1))" "$@" "$0")
  report=$(sbatch --parsable --dependency="afterok:${array%%;*}" --job-name=egossl-study-report --output="logs/%x-%j.out" "$@" --wrap "$EGOSSL study $STUDY --only report")
  echo "eval array $array ($workers workers), report $report after it"
  exit 0
fi

# Killed by a signal (time limit, preemption: SIGTERM): the cell in progress is
# lost, its claim lapses, and this task requeues to go on as a worker. Any
# other failure (a bad study file, a worker of another grid) is an error to read.
status=0
srun --kill-on-bad-exit=1 "$EGOSSL" study "$STUDY" --only eval || status=$?
if [ "$status" -ge 128 ]; then
  echo "worker ${SLURM_ARRAY_TASK_ID:-?} killed (exit $status): requeueing job ${SLURM_JOB_ID:-?}"
  scontrol requeue "${SLURM_JOB_ID}"
fi
exit "$status"
