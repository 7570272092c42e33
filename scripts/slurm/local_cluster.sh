#!/usr/bin/env bash
# A single-node Slurm on this host, for CI and for trying the job arrays locally:
#   scripts/slurm/local_cluster.sh start DIR   # munged, slurmctld, slurmd; state and logs in DIR
#   scripts/slurm/local_cluster.sh stop DIR    # stops the daemons it started (pid files in DIR)
# Needs Debian's slurm-wlm and munge (scripts/test.sh installs them). No accounting database:
# proctrack/linuxproc, task/none, the node's CPUs as `nproc` reports them. A daemon that does
# not come up fails the start with its log.
set -euo pipefail
cmd=${1:?usage: $0 start|stop DIR}
dir=$(realpath -m "${2:?usage: $0 start|stop DIR}")
host=$(hostname -s)
cpus=$(nproc)
mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512 ))
user=$(id -un)

dump_logs() { for f in "$dir"/log/*.log; do echo "--- $f"; tail -n 30 "$f"; done >&2; }

stop() {
  for d in slurmd slurmctld munged; do
    if [ -f "$dir/run/$d.pid" ]; then
      kill "$(cat "$dir/run/$d.pid")" 2>/dev/null || true
      rm -f "$dir/run/$d.pid"
    fi
  done
}

wait_for() { # what, command...
  local what=$1; shift
  for _ in $(seq 1 60); do "$@" >/dev/null 2>&1 && return 0; sleep 0.5; done
  echo "$what did not come up in 30 s" >&2; dump_logs; return 1
}

case "$cmd" in
  stop) stop; exit 0 ;;
  start) ;;
  *) echo "usage: $0 start|stop DIR" >&2; exit 2 ;;
esac

mkdir -p "$dir"/{etc,log,run,spool/ctld,spool/d,munge}
chmod 700 "$dir/munge"
# munge: its own key, socket and pid in DIR (no system service needed).
[ -f "$dir/munge/munge.key" ] || { dd if=/dev/urandom of="$dir/munge/munge.key" bs=1024 count=1 status=none; chmod 400 "$dir/munge/munge.key"; }
socket="$dir/munge/munge.socket"
munged --key-file="$dir/munge/munge.key" --socket="$socket" --pid-file="$dir/run/munged.pid" \
  --log-file="$dir/log/munged.log" --seed-file="$dir/munge/munge.seed" --force
wait_for munged munge -S "$socket" -n

cat > "$dir/etc/slurm.conf" <<CONF
ClusterName=robocluster-ci
SlurmctldHost=$host
SlurmUser=$user
SlurmdUser=$user
AuthType=auth/munge
AuthInfo=socket=$socket
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SlurmctldPidFile=$dir/run/slurmctld.pid
SlurmdPidFile=$dir/run/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
StateSaveLocation=$dir/spool/ctld
SlurmdSpoolDir=$dir/spool/d
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
SlurmctldPort=16817
SlurmdPort=16818
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=ci Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF="$dir/etc/slurm.conf"
slurmctld -f "$SLURM_CONF" -i
wait_for slurmctld scontrol ping
slurmd -f "$SLURM_CONF"
wait_for "slurmd (node idle)" bash -c "sinfo -h -o %t | grep -qE '^(idle|mix|alloc)'"
echo "slurm up: export SLURM_CONF=$SLURM_CONF"
