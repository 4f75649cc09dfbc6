#!/usr/bin/env bash
# A real Slurm cluster on this one machine, for the end-to-end tests of `pepper sweep --slurm`:
# munge, slurmctld and two emulated slurmd nodes (n1, n2) on this host, each node with 2 CPUs,
# one partition `debug` over both. Debian packages, run as root, no systemd needed.
#
#   scripts/slurm-local.sh start    install the packages if missing, write slurm.conf, start
#                                   the daemons, wait until both nodes are idle
#   scripts/slurm-local.sh stop     stop the daemons this script started, by their PIDs
#   scripts/slurm-local.sh status   say whether it is up
#
# State, logs and pid files go to $PEPPER_SLURM_DIR (default /var/tmp/pepper-slurm). The config
# is /etc/slurm/slurm.conf (where the client commands look); an existing one that this script did
# not write is left alone and start fails.
set -euo pipefail

STATE=${PEPPER_SLURM_DIR:-/var/tmp/pepper-slurm}
CONF=/etc/slurm/slurm.conf
MARK="# written by pepper scripts/slurm-local.sh"
NODES=(n1 n2)
MUNGE_PID=/run/munge/munged.pid

die() { echo "slurm-local: $*" >&2; exit 1; }
say() { echo "slurm-local: $*"; }

# Whether the pid in file $1 is alive and runs program $2.
alive() {
  local pid
  [ -f "$1" ] || return 1
  pid=$(cat "$1" 2>/dev/null) || return 1
  [ -n "$pid" ] && [ -d "/proc/$pid" ] || return 1
  tr '\0' ' ' <"/proc/$pid/cmdline" 2>/dev/null | grep -q "$2"
}

install_if_missing() {
  local need=()
  for pair in munged:munge slurmctld:slurmctld slurmd:slurmd sbatch:slurm-client; do
    command -v "${pair%%:*}" >/dev/null 2>&1 || [ -x "/usr/sbin/${pair%%:*}" ] || need+=("${pair##*:}")
  done
  if [ ${#need[@]} -gt 0 ]; then
    say "installing: ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  fi
}

write_conf() {
  local host
  host=$(hostname -s)
  if [ -f "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
    die "$CONF exists and was not written by this script; not touching it"
  fi
  mkdir -p /etc/slurm "$STATE/spool/ctld" "$STATE/log"
  for n in "${NODES[@]}"; do mkdir -p "$STATE/spool/$n"; done
  cat >"$CONF" <<EOF
$MARK
ClusterName=pepper-local
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=$STATE/spool/ctld
SlurmdSpoolDir=$STATE/spool/%n
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd-%n.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd-%n.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
KillWait=5
MinJobAge=600
SlurmdTimeout=60
InactiveLimit=0
SchedulerParameters=sched_min_interval=200000
NodeName=n1 NodeHostname=$host NodeAddr=127.0.0.1 Port=17001 CPUs=2 RealMemory=2000
NodeName=n2 NodeHostname=$host NodeAddr=127.0.0.1 Port=17002 CPUs=2 RealMemory=2000
PartitionName=debug Nodes=n[1-2] Default=YES MaxTime=INFINITE State=UP
EOF
}

start() {
  [ "$(id -u)" = 0 ] || die "start needs root (it installs packages and starts daemons)"
  install_if_missing
  if alive "$STATE/slurmctld.pid" slurmctld; then
    say "already running"
    return 0
  fi
  write_conf
  # munge: its own user, its socket and pid under /run/munge.
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge
  if [ ! -s /etc/munge/munge.key ]; then
    mkdir -p /etc/munge
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none
    chown munge:munge /etc/munge/munge.key
    chmod 400 /etc/munge/munge.key
  fi
  if ! alive "$MUNGE_PID" munged; then
    runuser -u munge -- /usr/sbin/munged
  fi
  munge -n | unmunge >/dev/null || die "munge does not work (see /var/log/munge/munged.log)"
  # The daemons in the foreground (-D) of their own sessions; they write their pid files.
  setsid /usr/sbin/slurmctld -D >>"$STATE/log/slurmctld.out" 2>&1 </dev/null &
  for n in "${NODES[@]}"; do
    setsid /usr/sbin/slurmd -D -N "$n" >>"$STATE/log/slurmd-$n.out" 2>&1 </dev/null &
  done
  local i idle=0
  for i in $(seq 1 90); do
    idle=$(sinfo -h -N -o '%N %T' 2>/dev/null | grep -c ' idle' || true)
    [ "$idle" -ge ${#NODES[@]} ] && break
    sleep 1
  done
  if [ "$idle" -lt ${#NODES[@]} ]; then
    sinfo -N 2>&1 | sed 's/^/  /' >&2 || true
    tail -n 5 "$STATE/log/slurmctld.log" "$STATE"/log/slurmd-*.log 2>/dev/null | sed 's/^/  /' >&2 || true
    stop >/dev/null 2>&1 || true
    die "the nodes did not come up within 90 s (logs in $STATE/log)"
  fi
  say "up: partition debug, nodes n[1-2] (2 CPUs each); state in $STATE"
}

# Sends TERM to the pid in file $1 (if it runs $2), then KILL after 10 s.
stop_pid() {
  local file=$1 prog=$2 pid i
  alive "$file" "$prog" || { rm -f "$file"; return 0; }
  pid=$(cat "$file")
  kill -TERM "$pid" 2>/dev/null || true
  for i in $(seq 1 50); do
    [ -d "/proc/$pid" ] || break
    sleep 0.2
  done
  if [ -d "/proc/$pid" ]; then kill -KILL "$pid" 2>/dev/null || true; fi
  rm -f "$file"
}

stop() {
  # Cancel what is still queued or running on this cluster, so no job outlives its daemons.
  if alive "$STATE/slurmctld.pid" slurmctld; then
    local jobs i
    jobs=$(squeue -h -o %A 2>/dev/null | sort -u | tr '\n' ' ')
    if [ -n "${jobs// /}" ]; then
      say "cancelling jobs: $jobs"
      # shellcheck disable=SC2086
      scancel $jobs 2>/dev/null || true
      for i in $(seq 1 30); do
        [ -z "$(squeue -h -o %A 2>/dev/null)" ] && break
        sleep 1
      done
    fi
  fi
  for n in "${NODES[@]}"; do stop_pid "$STATE/slurmd-$n.pid" slurmd; done
  stop_pid "$STATE/slurmctld.pid" slurmctld
  stop_pid "$MUNGE_PID" munged
  say "stopped"
}

status() {
  if alive "$STATE/slurmctld.pid" slurmctld && sinfo >/dev/null 2>&1; then
    sinfo -N
  else
    say "not running"
    return 1
  fi
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) die "usage: $0 start|stop|status" ;;
esac
