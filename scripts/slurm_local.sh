#!/usr/bin/env bash
# Start a one-node SLURM cluster on this machine (Debian's slurm-wlm + munge), for testing the
# cluster path of `bench run --executor slurm`. Needs root. Idempotent: a running cluster is kept.
#   ./scripts/slurm_local.sh          install if needed, configure, start; waits until the node is idle
#   ./scripts/slurm_local.sh stop     stop the daemons
set -euo pipefail

if [ "${1:-}" = "stop" ]; then
    for daemon in slurmd slurmctld munged; do
        pkill -x "$daemon" || true
        for _ in $(seq 20); do pgrep -x "$daemon" >/dev/null || break; sleep 0.5; done
        pkill -9 -x "$daemon" || true
    done
    exit 0
fi

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q
    apt-get install -y -q --no-install-recommends slurm-wlm munge
fi

host=$(hostname -s)
cpus=$(nproc)
mem_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512 ))
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge /var/lib/munge /var/log/munge
cat > /etc/slurm/slurm.conf <<EOF
ClusterName=bench
SlurmctldHost=${host}
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
ReturnToService=2
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
SlurmctldParameters=preempt_send_user_signal
JobRequeue=1
MinJobAge=60
NodeName=${host} CPUs=${cpus} RealMemory=${mem_mb} State=UNKNOWN
PartitionName=debug Nodes=${host} Default=YES MaxTime=INFINITE State=UP OverSubscribe=YES
EOF

if [ ! -s /etc/munge/munge.key ]; then
    mkdir -p /etc/munge
    if command -v mungekey >/dev/null; then mungekey -c -f -k /etc/munge/munge.key; else
        dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key 2>/dev/null; fi
fi
chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge
chmod 0700 /etc/munge && chmod 0400 /etc/munge/munge.key
munge_ok() { munge -n 2>/dev/null | unmunge >/dev/null 2>&1; }
if ! munge_ok; then
    pkill -x munged || true
    sleep 1
    runuser -u munge -- /usr/sbin/munged
    for _ in $(seq 20); do munge_ok && break; sleep 0.5; done
fi
munge_ok || { echo "slurm_local.sh: munged does not work" >&2; exit 1; }
for daemon in slurmctld slurmd; do
    for _ in $(seq 5); do  # a daemon may fail to bind while an old one is still shutting down
        pgrep -x "$daemon" >/dev/null && break
        "$daemon" || true
        sleep 1
    done
done

for _ in $(seq 60); do
    if timeout 5 sinfo -h -o "%T" 2>/dev/null | grep -qE "idle|mix|alloc"; then
        sinfo
        exit 0
    fi
    timeout 5 scontrol update nodename="${host}" state=resume >/dev/null 2>&1 || true
    sleep 1
done
echo "slurm_local.sh: the node did not come up; see /var/log/slurm/" >&2
sinfo >&2 || true
exit 1
