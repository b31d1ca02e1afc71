#!/usr/bin/env bash
# A single-node Slurm on this machine, for the Slurm tests (tests/it/slurm.rs): Debian's
# slurm-wlm and munge (scripts/setup.sh installs them), configured for this host — all its CPUs
# and memory, two GPUs by count only (so that deploy/slurm-train.sh's --gpus-per-task is
# satisfied; nothing is bound), no cgroups — and started as root.
#
#   scripts/slurm-local.sh start   # 0 once the node is idle; 3 when this machine cannot run it
#                                  # (not root, slurm-wlm not installed); 2 when it fails to start
#   scripts/slurm-local.sh stop
#
# It writes /etc/slurm/slurm.conf and gres.conf, a munge key if there is none, and state
# under /var/spool/slurm*; it is meant for CI and throw-away machines, not for a real cluster.
set -euo pipefail
cmd="${1:-start}"
log() { echo "slurm-local: $*" >&2; }

if [ "$cmd" = stop ]; then
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
  exit 0
fi
[ "$cmd" = start ] || { log "usage: slurm-local.sh start|stop"; exit 2; }
if [ "$(id -u)" -ne 0 ]; then log "needs root (it starts munged, slurmctld and slurmd)"; exit 3; fi
for b in munged slurmctld slurmd sinfo sbatch; do
  command -v "$b" >/dev/null || { log "$b is not installed (scripts/setup.sh installs slurm-wlm and munge)"; exit 3; }
done

host="$(hostname -s)"
getent hosts "$host" >/dev/null || echo "127.0.0.1 $host" >> /etc/hosts
cpus="$(nproc)"
mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))

mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge /etc/slurm \
  /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key 2>/dev/null
fi
chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge
chmod 400 /etc/munge/munge.key
if ! pgrep -x munged >/dev/null; then
  runuser -u munge -- munged || { log "munged did not start (see /var/log/munge/munged.log)"; exit 2; }
fi

cat > /etc/slurm/slurm.conf <<CONF
ClusterName=tpp-local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
MpiDefault=none
GresTypes=gpu
NodeName=$host CPUs=$cpus RealMemory=$mem Gres=gpu:2 State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
CONF
# Two "GPUs" by device files every machine has: Slurm counts devices by file (a count alone
# registers none); no cgroup binds them, and tpp trains on the CPU here (BURN_DEVICE=flex).
echo "NodeName=$host Name=gpu File=/dev/null,/dev/zero" > /etc/slurm/gres.conf

pkill -x slurmd 2>/dev/null || true
pkill -x slurmctld 2>/dev/null || true
sleep 1
slurmctld -c || { log "slurmctld did not start (see /var/log/slurm/slurmctld.log)"; exit 2; }
slurmd || { log "slurmd did not start (see /var/log/slurm/slurmd.log)"; exit 2; }
for _ in $(seq 1 30); do
  state="$(sinfo -h -n "$host" -o %t 2>/dev/null || true)"
  case "$state" in
    idle*|mix*|alloc*) log "node $host is $state ($cpus CPUs, ${mem} MB)"; exit 0 ;;
  esac
  sleep 1
done
log "the node did not become idle within 30 s (sinfo: ${state:-nothing}; see /var/log/slurm/)"
exit 2
