#!/usr/bin/env bash
# A one-node SLURM cluster on loopback, for egossl's tests and for trying the
# sbatch scripts before a real cluster (docs/DISTRIBUTED.md, "A local cluster").
#
#   scripts/slurm_local.sh start DIR   # installs slurm-wlm and munge if missing,
#                                      # starts munged, slurmctld, slurmd; waits for the node
#   export SLURM_CONF=DIR/slurm.conf   # what sbatch, srun, scontrol, squeue read
#   scripts/slurm_local.sh stop DIR    # stops what start started (by pid)
#
# Everything it writes is in DIR (configuration, munge key and socket, state,
# spool, logs, pids); outside DIR it changes nothing but the packages. The node
# is this host with its cores and memory (`slurmd -C`), one partition `local`,
# jobs requeued on request, a node back in service by itself after a restart.
set -euo pipefail

usage() { echo "usage: $0 start|stop DIR" >&2; exit 2; }
[ "$#" -eq 2 ] || usage
action="$1"
dir="$2"

# Ports of their own, so a cluster already on this host is left alone.
CTLD_PORT="${EGOSSL_SLURMCTLD_PORT:-16817}"
SLURMD_PORT="${EGOSSL_SLURMD_PORT:-16818}"

install_packages() {
  command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null && command -v sbatch >/dev/null && return 0
  local sudo=()
  [ "$(id -u)" -eq 0 ] || sudo=(sudo -n)
  echo "[slurm_local] installing slurm-wlm and munge (Debian packages)" >&2
  DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -q --no-install-recommends slurm-wlm munge >"$dir/apt.log" 2>&1 ||
    { DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get update -q >>"$dir/apt.log" 2>&1 &&
      DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -q --no-install-recommends slurm-wlm munge >>"$dir/apt.log" 2>&1; } ||
    { echo "[slurm_local] cannot install slurm-wlm and munge (see $dir/apt.log)" >&2; exit 1; }
}

write_config() {
  local node user
  # `slurmd -C` prints this host's NodeName=... CPUs=... line; the node is reached on loopback.
  node="$(slurmd -C | head -n 1) NodeAddr=127.0.0.1 State=UNKNOWN"
  user="$(id -un)"
  local name="${node#NodeName=}"
  name="${name%% *}"
  cat >"$dir/slurm.conf" <<CONF
ClusterName=egossl-local
SlurmctldHost=$name(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=$user
SlurmdUser=$user
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$dir/munge/munge.socket
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$dir/log/jobcomp.txt
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
ReturnToService=2
JobRequeue=1
MinJobAge=3600
KillWait=10
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=30
MpiDefault=none
$node
PartitionName=local Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
}

start_munge() {
  mkdir -p "$dir/munge"
  chmod 0700 "$dir/munge"
  [ -f "$dir/munge/munge.key" ] || { head -c 1024 /dev/urandom >"$dir/munge/munge.key"; chmod 0400 "$dir/munge/munge.key"; }
  # --force: the folder sits under /tmp, whose sticky bit munged would otherwise refuse.
  munged --force --key-file="$dir/munge/munge.key" --socket="$dir/munge/munge.socket" \
    --pid-file="$dir/munged.pid" --log-file="$dir/log/munged.log" --seed-file="$dir/munge/munged.seed"
}

wait_for_node() {
  local i state
  for i in $(seq 1 60); do
    state="$(sinfo -h -o %T 2>/dev/null | head -n 1 || true)"
    case "$state" in idle*|mix*|alloc*) echo "[slurm_local] node $state after ${i}s" >&2; return 0 ;; esac
    sleep 1
  done
  echo "[slurm_local] the node did not come up in 60 s (state: ${state:-none}); logs in $dir/log" >&2
  return 1
}

start() {
  mkdir -p "$dir/state" "$dir/spool" "$dir/log"
  dir="$(cd "$dir" && pwd)"
  install_packages
  write_config
  export SLURM_CONF="$dir/slurm.conf"
  start_munge
  slurmctld -f "$SLURM_CONF" -i
  slurmd -f "$SLURM_CONF"
  wait_for_node || { stop; exit 1; }
  echo "export SLURM_CONF=$SLURM_CONF"
}

stop() {
  local daemon pid
  for daemon in slurmd slurmctld munged; do
    [ -f "$dir/$daemon.pid" ] || continue
    pid="$(cat "$dir/$daemon.pid")"
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$pid" 2>/dev/null || true
    rm -f "$dir/$daemon.pid"
  done
}

case "$action" in
  start) start ;;
  stop) stop ;;
  *) usage ;;
esac
