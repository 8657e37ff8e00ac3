#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, from Debian's packages, for trying the slurm profile for real.
#
#   workflow/profiles/slurm/local-cluster.sh            # set up (first time) and start; waits until the node is idle
#   workflow/profiles/slurm/local-cluster.sh --stop     # stop every daemon this script started
#   workflow/profiles/slurm/local-cluster.sh --status   # what runs, sinfo
#
# Needs root on Debian/Ubuntu (installs slurmctld slurmd slurm-client slurmdbd munge mariadb-server when missing).
# What it sets up:
#   munge      the key /etc/munge/munge.key (created if missing), munged
#   accounting slurmdbd on MariaDB (database slurm_acct_db, user slurm, a random password kept in
#              /etc/slurm/slurmdbd.conf, mode 600): the executor plugin reads job states with sacct
#   slurm.conf ClusterName=transnet, one node with the CPUs and RealMemory that `slurmd -C` reports for
#              this machine, one partition `cpu` (default), select/cons_tres with CR_Core_Memory (CPUs and
#              --mem are consumed), no cgroups (proctrack/linuxproc, task/none: works inside containers too;
#              --mem is then a scheduling quantity, not an enforced limit), time limits enforced (KillWait 10 s),
#              finished jobs kept 600 s in slurmctld (MinJobAge: the profile reads job states with squeue),
#              job comments stored (sacct shows the plugin's rule_<rule>_wildcards_...), jobs inherit the
#              submitter's nice value (PropagatePrioProcess=1)
#   daemons    slurmctld, slurmd; waits until `sinfo` shows the node idle
# Idempotent: a step that is already done is skipped; a changed slurm.conf restarts slurmctld/slurmd.
# Each failing step prints one line `local-cluster: FAILED: <step>: <why>` (details in /var/log/slurm/ or
# $STATE/*.log) and exits 1. --stop stops only what this script started (pid files under $STATE), so a
# MariaDB or munged that ran before is left alone.
set -uo pipefail

CLUSTER=transnet
PARTITION=cpu
ETC=/etc/slurm
STATE=/var/lib/transnet-local-cluster  # pid markers and logs of this script
RUN=/run/slurm
PACKAGES=(slurmctld slurmd slurm-client slurmdbd munge mariadb-server)

say() { echo "local-cluster: $*"; }
fail() { echo "local-cluster: FAILED: $*" >&2; exit 1; }

wait_for() {  # wait_for SECONDS COMMAND...: true once COMMAND succeeds
    local until=$((SECONDS + $1)); shift
    while ! "$@" >/dev/null 2>&1; do
        ((SECONDS >= until)) && return 1
        sleep 1
    done
}

pid_alive() { [[ -s $1 ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

munge_ok() { munge -n 2>/dev/null | unmunge >/dev/null 2>&1; }
db_ok() { mariadb-admin --protocol=socket ping >/dev/null 2>&1; }
dbd_ok() { sacctmgr -n -P show cluster format=cluster >/dev/null 2>&1; }
ctld_ok() { scontrol ping 2>/dev/null | grep -q "is UP"; }
node_state() { sinfo -h -N -n "$NODE" -o %T 2>/dev/null | head -1; }
node_idle() { [[ $(node_state) == idle ]]; }

NODE=$(hostname -s)

start_munge() {
    if [[ ! -s /etc/munge/munge.key ]]; then
        mungekey --create >/dev/null 2>&1 || fail "munge: mungekey --create"
        chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
        say "munge: created /etc/munge/munge.key"
    fi
    if munge_ok; then say "munge: running"; return; fi
    install -d -o munge -g munge -m 755 /run/munge
    runuser -u munge -- /usr/sbin/munged >"$STATE/munged.log" 2>&1 || fail "munge: munged did not start ($(tail -1 "$STATE/munged.log"))"
    cp /run/munge/munged.pid "$STATE/munged.pid" 2>/dev/null
    wait_for 15 munge_ok || fail "munge: munge -n | unmunge fails"
    say "munge: started"
}

start_mariadb() {
    if ! db_ok; then
        install -d -o mysql -g root -m 755 /run/mysqld
        setsid /usr/sbin/mariadbd --user=mysql --innodb-lock-wait-timeout=900 >"$STATE/mariadb.log" 2>&1 </dev/null &
        echo $! >"$STATE/mariadbd.pid"
        wait_for 60 db_ok || fail "accounting: MariaDB did not answer within 60 s (see $STATE/mariadb.log)"
        say "accounting: MariaDB started"
    else
        say "accounting: MariaDB running"
    fi
    local pass
    pass=$(sed -n 's/^StoragePass=//p' "$ETC/slurmdbd.conf" 2>/dev/null)
    [[ -n $pass ]] || pass=$(head -c 18 /dev/urandom | base64 | tr -d '/+=')
    mariadb --protocol=socket -e "CREATE DATABASE IF NOT EXISTS slurm_acct_db;
        CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY '$pass';
        ALTER USER 'slurm'@'localhost' IDENTIFIED BY '$pass';
        GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost';" >"$STATE/mariadb-setup.log" 2>&1 ||
        fail "accounting: creating database slurm_acct_db / user slurm ($(tail -1 "$STATE/mariadb-setup.log"))"
    write_file "$ETC/slurmdbd.conf" 600 slurm <<EOF
# written by workflow/profiles/slurm/local-cluster.sh
AuthType=auth/munge
DbdHost=localhost
SlurmUser=slurm
PidFile=$RUN/slurmdbd.pid
LogFile=/var/log/slurm/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageUser=slurm
StoragePass=$pass
StorageLoc=slurm_acct_db
EOF
}

CHANGED=0  # set by write_file when it replaced a file
write_file() {  # write_file PATH MODE OWNER < content: replaces PATH only when the content differs
    local tmp
    tmp=$(mktemp)
    cat >"$tmp"
    if [[ -f $1 ]] && cmp -s "$tmp" "$1"; then rm -f "$tmp"; return; fi
    install -m "$2" -o "$3" -g "$3" "$tmp" "$1" || fail "config: cannot write $1"
    rm -f "$tmp"
    CHANGED=1
    say "config: wrote $1"
}

start_daemon() {  # start_daemon STEP NAME: start /usr/sbin/NAME unless its $RUN/NAME.pid is alive, record that pid
    local step=$1 name=$2
    if pid_alive "$RUN/$name.pid"; then say "$step: $name running"; return; fi
    "/usr/sbin/$name" >"$STATE/$name.log" 2>&1 || fail "$step: $name did not start (see /var/log/slurm/$name.log)"
    wait_for 60 pid_alive "$RUN/$name.pid" || fail "$step: $name exited (see /var/log/slurm/$name.log)"
    cp "$RUN/$name.pid" "$STATE/$name.pid"
    say "$step: $name started"
}

start_slurmdbd() {
    install -d -o slurm -g slurm -m 755 "$RUN" /var/log/slurm
    if [[ $DBD_CHANGED == 1 ]] && pid_alive "$RUN/slurmdbd.pid"; then
        kill "$(cat "$RUN/slurmdbd.pid")"; wait_for 20 bash -c "! kill -0 $(cat "$RUN/slurmdbd.pid")"
    fi
    start_daemon accounting slurmdbd
    wait_for 60 dbd_ok || fail "accounting: sacctmgr cannot reach slurmdbd (see /var/log/slurm/slurmdbd.log)"
    if ! sacctmgr -n -P show cluster format=cluster | grep -qx "$CLUSTER"; then
        sacctmgr -i add cluster "$CLUSTER" >"$STATE/sacctmgr.log" 2>&1 || fail "accounting: sacctmgr add cluster $CLUSTER ($(tail -1 "$STATE/sacctmgr.log"))"
        say "accounting: cluster $CLUSTER registered"
    fi
}

write_slurm_conf() {
    local node
    node=$(slurmd -C 2>/dev/null | head -1)
    [[ $node == NodeName=* ]] || fail "slurm.conf: slurmd -C gave no node line"
    # slurmd -C: NodeName=<host> CPUs=.. Boards=.. SocketsPerBoard=.. CoresPerSocket=.. ThreadsPerCore=.. RealMemory=..
    write_file "$ETC/slurm.conf" 644 root <<EOF
# written by workflow/profiles/slurm/local-cluster.sh: a one-node cluster on this machine
ClusterName=$CLUSTER
SlurmctldHost=$NODE
SlurmUser=slurm
AuthType=auth/munge
StateSaveLocation=/var/lib/slurm/slurmctld
SlurmdSpoolDir=/var/lib/slurm/slurmd
SlurmctldPidFile=$RUN/slurmctld.pid
SlurmdPidFile=$RUN/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
KillWait=10
PropagatePrioProcess=1
MinJobAge=600
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
AccountingStoreFlags=job_comment
JobAcctGatherType=jobacct_gather/linux
JobAcctGatherFrequency=10
$node State=UNKNOWN
PartitionName=$PARTITION Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
}

start_slurm() {
    if [[ $CONF_CHANGED == 1 ]] && ctld_ok; then
        say "slurm: slurm.conf changed, restarting slurmctld and slurmd"
        scontrol shutdown >/dev/null 2>&1
        wait_for 30 bash -c "! scontrol ping 2>/dev/null | grep -q 'is UP'"
        wait_for 30 bash -c "! { [[ -s $RUN/slurmd.pid ]] && kill -0 \$(cat $RUN/slurmd.pid); }"
    fi
    start_daemon slurm slurmctld
    wait_for 60 ctld_ok || fail "slurm: slurmctld does not answer scontrol ping (see /var/log/slurm/slurmctld.log)"
    start_daemon slurm slurmd
    if ! wait_for 60 node_idle; then
        case $(node_state) in
            down* | drain* | drained*)
                scontrol update nodename="$NODE" state=resume >/dev/null 2>&1
                wait_for 30 node_idle ;;
        esac
    fi
    node_idle || fail "slurm: node $NODE is '$(node_state)', not idle, after 90 s (see /var/log/slurm/slurmd.log; scontrol show node $NODE)"
    say "ready: $(sinfo -h -o '%P %a %D %T %c CPUs %m MB' | head -1) (node $NODE)"
}

stop_pid() {  # stop_pid NAME PIDFILE: kill the process whose id this script recorded
    local name=$1 pidfile=$2
    if pid_alive "$pidfile"; then
        kill "$(cat "$pidfile")"
        wait_for 30 bash -c "! kill -0 $(cat "$pidfile") 2>/dev/null" || fail "stop: $name (pid $(cat "$pidfile")) still runs after 30 s"
        say "stop: $name stopped"
    fi
    rm -f "$pidfile"
}

stop_all() {
    if pid_alive "$STATE/slurmctld.pid" && ctld_ok; then  # stops slurmctld and slurmd, saving the controller's state
        scontrol shutdown >/dev/null 2>&1 || fail "stop: scontrol shutdown"
    fi
    stop_pid slurmctld "$STATE/slurmctld.pid"
    stop_pid slurmd "$STATE/slurmd.pid"
    stop_pid slurmdbd "$STATE/slurmdbd.pid"
    if pid_alive "$STATE/mariadbd.pid"; then
        mariadb-admin --protocol=socket shutdown >/dev/null 2>&1
    fi
    stop_pid MariaDB "$STATE/mariadbd.pid"
    stop_pid munged "$STATE/munged.pid"
    say "stopped (what this script started; logs in /var/log/slurm and $STATE)"
}

status() {
    for d in munged mariadbd slurmdbd slurmctld slurmd; do
        if pid_alive "$STATE/$d.pid"; then say "$d: running (pid $(cat "$STATE/$d.pid"))"; else say "$d: not running (none started by this script)"; fi
    done
    sinfo 2>&1 | sed 's/^/local-cluster: /'
}

case ${1:---start} in
    --start | start) ;;
    --stop | stop) [[ $EUID == 0 ]] || fail "stop: needs root"; mkdir -p "$STATE"; stop_all; exit 0 ;;
    --status | status) mkdir -p "$STATE" 2>/dev/null; status; exit 0 ;;
    -h | --help) sed -n '2,20p' "$0"; exit 0 ;;
    *) fail "usage: $0 [--start|--stop|--status]" ;;
esac

[[ $EUID == 0 ]] || fail "setup: needs root (installs packages, writes /etc/slurm, starts daemons)"
mkdir -p "$STATE" || fail "setup: cannot create $STATE"
missing=()
for bin in slurmctld slurmd sbatch sacct slurmdbd munged mariadbd; do
    command -v "$bin" >/dev/null 2>&1 || [[ -x /usr/sbin/$bin ]] || missing+=("$bin")
done
if ((${#missing[@]})); then
    command -v apt-get >/dev/null || fail "packages: ${missing[*]} missing and no apt-get (install SLURM, munge and MariaDB)"
    say "packages: installing ${PACKAGES[*]} (apt-get; log $STATE/apt.log)"
    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${PACKAGES[@]}"; } \
        >"$STATE/apt.log" 2>&1 || fail "packages: apt-get install ${PACKAGES[*]} (see $STATE/apt.log)"
fi
start_munge
CHANGED=0; write_slurm_conf; CONF_CHANGED=$CHANGED  # first: sacctmgr reads it too
CHANGED=0; start_mariadb; DBD_CHANGED=$CHANGED
start_slurmdbd
start_slurm
