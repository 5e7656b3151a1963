#!/usr/bin/env bash
# A one-node Slurm cluster on this machine (localhost), for the sweep tests
# and for trying `macacc sweep slurm` without a real cluster.
#
#   scripts/slurm-local.sh start    install (Debian slurm-wlm, munge) if
#                                   missing, configure, start; idempotent
#   scripts/slurm-local.sh stop     stop the daemons this script started
#   scripts/slurm-local.sh status   sinfo
#
# Sourced (scripts/components/30-slurm.sh) it only defines the functions.
# Must run as root (apt-get, the daemons run as root: SlurmUser=root).
# Everything it writes lives in $SLURM_LOCAL_DIR (default /tmp/macacc-slurm);
# the configuration is /etc/slurm/slurm.conf when that file is absent or
# was written by this script, otherwise $SLURM_LOCAL_DIR/slurm.conf (then
# export SLURM_CONF=that file before using the Slurm commands).

SLURM_LOCAL_DIR=${SLURM_LOCAL_DIR:-/tmp/macacc-slurm}
_slurm_marker="# macacc one-node cluster (scripts/slurm-local.sh)"

# True when a controller answers with the current SLURM_CONF (`scontrol
# ping` returns at once when it is down; sinfo keeps retrying).
slurm_local_answers() {
  command -v scontrol >/dev/null 2>&1 && timeout 10 scontrol ping >/dev/null 2>&1
}

_slurm_install() {
  local missing=()
  command -v slurmctld >/dev/null 2>&1 || missing+=(slurmctld)
  command -v slurmd >/dev/null 2>&1 || missing+=(slurmd)
  command -v sbatch >/dev/null 2>&1 || missing+=(slurm-client)
  command -v munged >/dev/null 2>&1 || missing+=(munge)
  [ ${#missing[@]} -eq 0 ] && return 0
  echo "slurm-local: installing ${missing[*]} (Debian packages)" >&2
  apt-get update -qq
  # The packages try to start their services; there is no init here, and
  # this script starts the daemons itself.
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    slurm-wlm munge >/dev/null
}

_slurm_conf_path() {
  if [ ! -e /etc/slurm/slurm.conf ] || grep -qF "$_slurm_marker" /etc/slurm/slurm.conf; then
    echo /etc/slurm/slurm.conf
  else
    echo "$SLURM_LOCAL_DIR/slurm.conf"
  fi
}

_slurm_write_conf() {
  local conf=$1 node cpus mem
  node=$(hostname -s)
  cpus=$(nproc)
  # A little below the total: slurmd drains a node that has less memory
  # than slurm.conf promises.
  mem=$(awk '/^MemTotal:/ { printf "%d", $2 / 1024 * 0.95 }' /proc/meminfo)
  mkdir -p "$(dirname "$conf")" "$SLURM_LOCAL_DIR"/{state,spool,log}
  cat >"$conf.tmp" <<EOF
$_slurm_marker
ClusterName=macacc
SlurmctldHost=$node(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$SLURM_LOCAL_DIR/state
SlurmdSpoolDir=$SLURM_LOCAL_DIR/spool
SlurmctldPidFile=$SLURM_LOCAL_DIR/slurmctld.pid
SlurmdPidFile=$SLURM_LOCAL_DIR/slurmd.pid
SlurmctldLogFile=$SLURM_LOCAL_DIR/log/slurmctld.log
SlurmdLogFile=$SLURM_LOCAL_DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
SlurmdParameters=config_overrides
KillWait=5
MinJobAge=600
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=main Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
  mv "$conf.tmp" "$conf"
}

_slurm_start_munge() {
  if munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    return 0
  fi
  if [ ! -s /etc/munge/munge.key ]; then
    mkdir -p /etc/munge
    if command -v mungekey >/dev/null 2>&1; then
      mungekey --create --keyfile=/etc/munge/munge.key
    else
      dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    fi
  fi
  chown munge:munge /etc/munge/munge.key 2>/dev/null || true
  chmod 0400 /etc/munge/munge.key
  mkdir -p /run/munge /var/lib/munge /var/log/munge
  chown munge:munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null || true
  # The pid file goes where the munge user may write.
  if id munge >/dev/null 2>&1; then
    runuser -u munge -- munged --pid-file=/run/munge/macacc-munged.pid
  else
    munged --force --pid-file=/run/munge/macacc-munged.pid
  fi
  echo munged >>"$SLURM_LOCAL_DIR/started"
}

# Start the cluster unless one answers. Exports SLURM_CONF and
# SLURM_LOCAL_STARTED=1 when this call started daemons.
slurm_local_start() {
  SLURM_LOCAL_STARTED=0
  if slurm_local_answers; then
    return 0
  fi
  _slurm_install
  local conf node i state
  conf=$(_slurm_conf_path)
  export SLURM_CONF=$conf
  if slurm_local_answers; then
    return 0
  fi
  mkdir -p "$SLURM_LOCAL_DIR"
  _slurm_write_conf "$conf"
  node=$(hostname -s)
  _slurm_start_munge
  # -c: a clean controller state (no jobs of an earlier cluster).
  slurmctld -c
  echo slurmctld >>"$SLURM_LOCAL_DIR/started"
  slurmd -N "$node"
  echo slurmd >>"$SLURM_LOCAL_DIR/started"
  SLURM_LOCAL_STARTED=1
  for ((i = 0; i < 300; i++)); do
    state=$(sinfo -h -N -n "$node" -o %t 2>/dev/null || true)
    if [ "$state" = idle ]; then
      return 0
    fi
    sleep 0.1
  done
  echo "slurm-local: node $node is not idle after 30 s (state '${state:-none}');" \
    "logs in $SLURM_LOCAL_DIR/log" >&2
  return 1
}

_slurm_kill_pidfile() {
  local f=$1 pid i
  [ -s "$f" ] || return 0
  pid=$(cat "$f")
  kill "$pid" 2>/dev/null || return 0
  for ((i = 0; i < 50; i++)); do
    kill -0 "$pid" 2>/dev/null || break
    sleep 0.1
  done
  rm -f "$f"
}

# Stop the daemons this script started (recorded in $SLURM_LOCAL_DIR/started).
slurm_local_stop() {
  [ -f "$SLURM_LOCAL_DIR/started" ] || return 0
  if grep -qx slurmd "$SLURM_LOCAL_DIR/started"; then
    _slurm_kill_pidfile "$SLURM_LOCAL_DIR/slurmd.pid"
  fi
  if grep -qx slurmctld "$SLURM_LOCAL_DIR/started"; then
    _slurm_kill_pidfile "$SLURM_LOCAL_DIR/slurmctld.pid"
  fi
  if grep -qx munged "$SLURM_LOCAL_DIR/started"; then
    _slurm_kill_pidfile /run/munge/macacc-munged.pid
  fi
  rm -f "$SLURM_LOCAL_DIR/started"
}

if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  set -euo pipefail
  case "${1:-}" in
    start)
      slurm_local_start
      echo "slurm-local: up (SLURM_CONF=$SLURM_CONF)"
      sinfo
      ;;
    stop) slurm_local_stop ;;
    status) sinfo ;;
    *)
      echo "usage: $0 start|stop|status" >&2
      exit 2
      ;;
  esac
fi
