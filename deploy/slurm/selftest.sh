#!/usr/bin/env bash
# Single-node Slurm self-test: brings up munge, slurmctld and slurmd under a temporary folder (no
# systemd), runs the paper scenario through sbatch/srun (1 coordinator + 5 player ranks), checks
# the result equals `qnash sim` bit for bit, and stops every daemon it started, by PID.
# Needs root and Debian's slurm-wlm and munge; .ci/run installs them.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
for tool in slurmctld slurmd srun sbatch munged mungekey python3; do
    command -v "$tool" >/dev/null || { echo "selftest: $tool is missing (apt-get install slurm-wlm munge)"; exit 1; }
done
qnash=${QNASH:-$root/target/release/qnash}
[ -x "$qnash" ] || cargo build --release --quiet

L=$(mktemp -d /tmp/qnash-slurm.XXXXXX)
chmod 755 "$L"
cleanup() {
    for pidfile in "$L/slurmd.pid" "$L/slurmctld.pid" "$L/munge-run/munged.pid"; do
        if [ -s "$pidfile" ]; then kill "$(cat "$pidfile")" 2>/dev/null || true; fi
    done
    sleep 1
    for pidfile in "$L/slurmd.pid" "$L/slurmctld.pid" "$L/munge-run/munged.pid"; do
        if [ -s "$pidfile" ]; then kill -9 "$(cat "$pidfile")" 2>/dev/null || true; fi
    done
    rm -rf "$L"
}
trap cleanup EXIT

mkdir -p "$L"/{munge,munge-run,state,spool,log}
chown munge: "$L/munge" "$L/munge-run"
chmod 700 "$L/munge"
chmod 755 "$L/munge-run"
runuser -u munge -- mungekey -c -k "$L/munge/munge.key"
runuser -u munge -- munged --key-file="$L/munge/munge.key" --socket="$L/munge-run/munge.sock" \
    --pid-file="$L/munge-run/munged.pid" --log-file="$L/munge/munged.log" --seed-file="$L/munge/munged.seed"

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
host=$(hostname)
cat > "$L/slurm.conf" <<CONF
ClusterName=qnashtest
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$L/munge-run/munge.sock
CredType=cred/munge
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
StateSaveLocation=$L/state
SlurmdSpoolDir=$L/spool
SlurmctldPidFile=$L/slurmctld.pid
SlurmdPidFile=$L/slurmd.pid
SlurmctldLogFile=$L/log/slurmctld.log
SlurmdLogFile=$L/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
NodeName=$host NodeAddr=127.0.0.1 CPUs=$(nproc) Boards=1 SocketsPerBoard=1 CoresPerSocket=$(nproc) ThreadsPerCore=1 RealMemory=1000 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:8
CONF
export SLURM_CONF=$L/slurm.conf
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"

for _ in $(seq 1 60); do
    state=$(sinfo -h -o %t 2>/dev/null | head -n1 || true)
    case "$state" in idle*|mix*|alloc*) break ;; esac
    sleep 1
done
echo "selftest: node state ${state:-unknown}"

run_dir=$L/run
mkdir -p "$run_dir"
export RUN_DIR=$run_dir QNASH=$qnash QNASH_LISTEN_HOST=127.0.0.1
sbatch --wait -n 6 -t 5 --output="$L/job.out" deploy/slurm/qnash.sbatch scenarios/paper-energy.toml || {
    echo "selftest: the job failed"; cat "$L/job.out" || true; tail -n 20 "$L/log/slurmctld.log" "$L/log/slurmd.log" || true; exit 1; }
cat "$L/job.out"

"$qnash" sim scenarios/paper-energy.toml --out "$L/sim" >/dev/null
python3 - "$run_dir/summary.json" "$L/sim/summary.json" <<'PY'
import json, sys
run, sim = (json.load(open(p)) for p in sys.argv[1:3])
assert run["final_states"] == sim["final_states"], "srun run differs from qnash sim"
assert run["final_error"] <= 1e-4, run["final_error"]
assert run["messages_lost"] == 0 and run["messages_duplicated"] == 0
print(f"selftest: srun run of {run['players']} players equals qnash sim bit for bit; final error {run['final_error']:.3e}")
PY
cmp "$run_dir/trajectory.csv" "$L/sim/trajectory.csv"
echo "selftest: passed"
