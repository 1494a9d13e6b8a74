#!/usr/bin/env bash
# Multi-node Slurm self-test on one machine: munge and slurmctld on the host, three slurmd "nodes",
# each in its own network namespace with its own address on a bridge made for this run. It runs
# the paper scenario through sbatch/srun with the coordinator on node 1 and the players spread
# cyclically, so that ring neighbours sit on different nodes, and checks:
#   0. every rank listened on its own node's address (run.json), no two neighbours on one node;
#   1. the lockstep run equals `qnash sim` bit for bit (final_states, trajectory.csv);
#   2. a real-time run survives an nft drop rule between two nodes with nothing lost;
#   3. every directed edge's payload and wire figures equal a single-machine `qnash run`.
# Everything it made (daemons, job processes, namespaces, bridge, veths, files) is removed by name
# or PID on exit, also when a check fails or the script is interrupted.
# Needs root, slurm-wlm, munge, iproute2, nftables and python3. Environment: QNASH (the binary),
# QNASH_KEEP=1 (keep the temporary folder for inspection; the network is removed regardless).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
say() { echo "multinode: $*"; }
die() { echo "multinode: FAILED: $*" >&2; exit 1; }
for tool in slurmctld slurmd srun sbatch sinfo squeue scancel munged mungekey python3 ip nft nsenter; do
    command -v "$tool" >/dev/null || die "$tool is missing (apt-get install slurm-wlm munge iproute2 nftables)"
done
[ "$(id -u)" = 0 ] || die "needs root (network namespaces, slurmd)"
qnash=${QNASH:-$root/target/release/qnash}
[ -x "$qnash" ] || cargo build --release --quiet
scenario=scenarios/paper-energy.toml
nodes=3
started=$SECONDS

# Names and a subnet of this run only: a tag from our PID, moved on while anything (a run of
# ours that was killed hard, another test) already uses the names or the subnet. 10.213.0.0/16
# stays clear of src/net/netns.rs (10.201.*).
links_of() { echo "qsmbr$1"; for i in $(seq 1 $nodes); do echo "qsmv$1-$i"; done; }
names_taken() { # tag: succeeds if a namespace or link of that tag exists
    local l i
    for l in $(links_of "$1"); do ip link show dev "$l" >/dev/null 2>&1 && return 0; done
    for i in $(seq 1 $nodes); do [ -e "/run/netns/qsm$1-$i" ] && return 0; done
    return 1
}
taken() { # tag, subnet octet
    names_taken "$1" && return 0
    ip -4 -o addr show | grep -q " 10\.213\.$2\." && return 0
    ip -4 route show | grep -q "10\.213\.$2\." && return 0
    return 1
}
tag=$(($$ % 100000))
net=$((tag % 250 + 1))
for _ in $(seq 1 50); do
    taken "$tag" "$net" || break
    tag=$(((tag + RANDOM) % 100000)); net=$((tag % 250 + 1))
done
taken "$tag" "$net" && die "no free tag and subnet after 50 tries"
bridge=qsmbr$tag
bridge_ip=10.213.$net.1
ns() { echo "qsm$tag-$1"; }
node_ip() { echo "10.213.$net.$((10 + $1))"; }
say "names qsm$tag-1..$nodes, bridge $bridge, subnet 10.213.$net.0/24"

L=$(mktemp -d /tmp/qnash-slurm-mn.XXXXXX)
chmod 755 "$L"
made_ns=()

# The daemons daemonize (so $! is not their pid) and may die or be killed before they write their
# pid files: find them by the paths of this run on their command lines, which no other process
# has. Bash reads /proc itself, so no helper process can match its own pattern.
our_daemons() {
    local p c
    for p in /proc/[0-9]*; do
        c=$(tr '\0' ' ' 2>/dev/null <"$p/cmdline") || continue
        case "$c" in
            "slurmd -f $L/slurm.conf "*|"slurmctld -f $L/slurm.conf "*|"munged --key-file=$L/munge/munge.key "*)
                echo "${p#/proc/}" ;;
        esac
    done
}
cleanup() {
    local rc=$? n l pids sig
    trap - EXIT INT TERM
    set +e
    [ -n "${SLURM_CONF:-}" ] && timeout 5 scancel --quiet --user=root 2>/dev/null
    for sig in TERM KILL; do
        # Every process inside one of our namespaces is ours: slurmd, slurmstepd, the job's tasks.
        for n in "${made_ns[@]}"; do
            pids=$(ip netns pids "$n" 2>/dev/null)
            [ -n "$pids" ] && kill "-$sig" $pids 2>/dev/null
        done
        pids=$(our_daemons)
        [ -n "$pids" ] && kill "-$sig" $pids 2>/dev/null
        # slurmd may ignore SIGTERM for a while: give everything a second, then SIGKILL.
        [ "$sig" = TERM ] && [ -n "$pids$(for n in "${made_ns[@]}"; do ip netns pids "$n"; done 2>/dev/null)" ] && sleep 1
    done
    for n in "${made_ns[@]}"; do ip netns delete "$n" 2>/dev/null; done
    for l in $(links_of "$tag"); do ip link delete "$l" 2>/dev/null; done
    if [ -n "$(our_daemons)" ] || names_taken "$tag"; then
        echo "multinode: cleanup left processes or network objects of tag $tag behind" >&2
        rc=1
    else
        say "cleanup: daemons stopped; namespaces, bridge and veths of tag $tag removed"
    fi
    if [ "${QNASH_KEEP:-0}" = 1 ]; then say "kept $L"; else rm -rf "$L"; fi
    exit "$rc"
}
trap cleanup EXIT
trap 'echo "multinode: interrupted" >&2; exit 130' INT
trap 'echo "multinode: terminated" >&2; exit 143' TERM

# --- network: a bridge with the controller's address, one namespace and veth per node --------
ip link add "$bridge" type bridge
ip addr add "$bridge_ip/24" dev "$bridge"
ip link set "$bridge" up
for i in $(seq 1 $nodes); do
    n=$(ns "$i")
    ip netns add "$n"
    made_ns+=("$n")
    ip link add "qsmv$tag-$i" type veth peer name "qsmp$tag-$i" netns "$n"
    ip link set "qsmv$tag-$i" master "$bridge" up
    ip -n "$n" addr add "$(node_ip "$i")/24" dev "qsmp$tag-$i"
    ip -n "$n" link set "qsmp$tag-$i" up
    ip -n "$n" link set lo up
done

# --- munge and slurm.conf --------------------------------------------------------------------
mkdir -p "$L"/{munge,munge-run,state,log}
chown munge: "$L/munge" "$L/munge-run"
chmod 700 "$L/munge"
chmod 755 "$L/munge-run"
runuser -u munge -- mungekey -c -k "$L/munge/munge.key"
runuser -u munge -- munged --key-file="$L/munge/munge.key" --socket="$L/munge-run/munge.sock" \
    --pid-file="$L/munge-run/munged.pid" --log-file="$L/munge/munged.log" --seed-file="$L/munge/munged.seed" ||
    die "munged did not start: $(tail -n 3 "$L/munge/munged.log" 2>/dev/null)"

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("", 0)); print(s.getsockname()[1])'; }
{
    cat <<CONF
ClusterName=qnmn$tag
SlurmctldHost=$(hostname)($bridge_ip)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$L/munge-run/munge.sock
CredType=cred/munge
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
StateSaveLocation=$L/state
SlurmdSpoolDir=$L/spool-%n
SlurmctldPidFile=$L/slurmctld.pid
SlurmdPidFile=$L/slurmd-%n.pid
SlurmctldLogFile=$L/log/slurmctld.log
SlurmdLogFile=$L/log/slurmd-%n.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
CONF
    for i in $(seq 1 $nodes); do
        echo "NodeName=node$i NodeAddr=$(node_ip "$i") CPUs=2 Boards=1 SocketsPerBoard=1 CoresPerSocket=2 ThreadsPerCore=1 RealMemory=1000 State=UNKNOWN"
    done
    echo "PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:8"
} >"$L/slurm.conf"
export SLURM_CONF=$L/slurm.conf

logs() {
    local f
    for f in "$L"/log/*.log; do [ -e "$f" ] && { echo "--- $f"; tail -n 15 "$f"; }; done >&2
}

# --- daemons ---------------------------------------------------------------------------------
slurmctld -f "$SLURM_CONF" || { logs; die "slurmctld did not start"; }
# `ip netns exec` would remount /sys and slurmd would fail on the cgroup mount: enter only the
# network namespace.
for i in $(seq 1 $nodes); do
    nsenter --net="/run/netns/$(ns "$i")" slurmd -f "$SLURM_CONF" -N "node$i" || { logs; die "slurmd of node$i did not start"; }
done
idle=0
until=$((SECONDS + 20))
while [ $SECONDS -lt $until ]; do
    idle=$(timeout 5 sinfo -h -N -o '%N %t' 2>/dev/null | grep -c ' idle' || true)
    [ "$idle" = "$nodes" ] && break
    sleep 0.5
done
if [ "$idle" != "$nodes" ]; then
    timeout 5 sinfo -N >&2 || true
    logs
    die "only $idle of $nodes nodes came up idle within 20 s"
fi
say "$nodes nodes idle after $((SECONDS - started)) s"

# --- one job: 1 coordinator + 5 players, cyclic over the nodes -------------------------------
# The ranks must find their own namespace's address by themselves: no QNASH_LISTEN_HOST. The
# lockstep job leaves rank.sh its default, the source address of the route towards srun's node
# (SLURM_LAUNCH_NODE_IPADDR); the partition job sets QNASH_ROUTE_TO to the controller's bridge
# address and fixed ports. Inside a node's namespace both give that node's address;
# check_layout verifies it.
unset QNASH_LISTEN_HOST QNASH_ROUTE_TO
export QNASH=$qnash
# sbatch --wait polls at growing intervals (seconds late here): submit, then poll scontrol.
submit() { # name, then extra sbatch options; the run folder is $L/<name>; prints the job id
    local name=$1
    shift
    mkdir -p "$L/$name"
    RUN_DIR=$L/$name sbatch --parsable -N "$nodes" -n 6 --distribution=cyclic -t 3 \
        --output="$L/$name.out" "$@" deploy/slurm/qnash.sbatch "$scenario"
}
job_state() { scontrol -o show job "$1" 2>/dev/null | sed -n 's/.*JobState=\([A-Z_]*\).*/\1/p'; }
wait_job() { # job id, bound in seconds; succeeds when the job COMPLETED (exit 0)
    local id=$1 until=$((SECONDS + $2)) st
    while [ $SECONDS -lt $until ]; do
        st=$(job_state "$id")
        case "$st" in
            COMPLETED) return 0 ;;
            PENDING|CONFIGURING|RUNNING|COMPLETING|"") sleep 0.2 ;;
            *) echo "multinode: job $id ended $st" >&2; return 1 ;;
        esac
    done
    echo "multinode: job $id still $(job_state "$id") after $2 s" >&2
    return 1
}
show_job() { echo "--- job output $L/$1.out"; cat "$L/$1.out" || true; }
job_failed() { # name, what went wrong
    show_job "$1" >&2
    tail -n 5 "$L/$1"/logs/*.log >&2 2>/dev/null || true
    logs
    die "$1 job: $2"
}

# The layout: rank.sh's lines say where each rank ran; run.json says where it listened.
check_layout() { # run folder, job output, port base (0: ephemeral ports)
    python3 - "$1/run.json" "$2" "$3" $(for i in $(seq 1 $nodes); do echo "node$i=$(node_ip "$i")"; done) <<'PY'
import json, re, sys
run = json.load(open(sys.argv[1]))
out = open(sys.argv[2]).read()
base = int(sys.argv[3])
node_ip = dict(a.split("=") for a in sys.argv[4:])
host = lambda addr: addr.rsplit(":", 1)[0]
port = lambda addr: int(addr.rsplit(":", 1)[1])
ranks = {int(r): (n, h) for r, n, h in re.findall(r"rank\.sh: rank (\d+) on node (\S+) listens on (\S+):\d+ ", out)}
assert len(ranks) == 6, f"expected 6 rank lines in the job output, got {ranks}"
for r, (n, h) in ranks.items():
    assert node_ip.get(n) == h, f"rank {r} on {n} chose {h}, not its node's address {node_ip.get(n)}"
if base:
    got = [port(run["coordinator"])] + [port(p["listen"]) for p in sorted(run["players"], key=lambda p: p["id"])]
    assert got == [base + r for r in range(6)], f"ports {got}, asked for {base}+rank"
assert host(run["coordinator"]) == node_ip["node1"] == ranks[0][1], f"coordinator at {run['coordinator']}"
at = {p["id"]: host(p["listen"]) for p in run["players"]}
for p in run["players"]:
    assert at[p["id"]] == ranks[p["id"]][1], f"player {p['id']} listens on {p['listen']}, rank.sh said {ranks[p['id']]}"
    assert not at[p["id"]].startswith("127."), f"player {p['id']} on loopback"
n = len(at)
ring = [(i, i % n + 1) for i in range(1, n + 1)]
for i, j in ring:
    assert at[i] != at[j], f"neighbours {i} and {j} share the node {at[i]}"
hosts = {at[i] for e in ring for i in e}
assert len(hosts) >= 3, f"links carried by only {sorted(hosts)}"
print(f"multinode: coordinator {run['coordinator']}; " + ", ".join(f"player {i} {p}" for i, p in sorted(at.items())))
print(f"multinode: {len(ring)} ring links between {len(hosts)} hosts {sorted(hosts)}, no two neighbours on one node")
PY
}

# 1. lockstep, bit for bit against the simulator
id=$(submit lockstep) || die "sbatch refused the lockstep job"
wait_job "$id" 60 || job_failed lockstep "it did not complete"
show_job lockstep
say "lockstep job done after $((SECONDS - started)) s"
check_layout "$L/lockstep" "$L/lockstep.out" 0 || job_failed lockstep "the layout is not what was asked for"
"$qnash" sim "$scenario" --out "$L/sim" >/dev/null || die "qnash sim failed"
python3 - "$L/lockstep/summary.json" "$L/sim/summary.json" <<'PY' || die "check 1: the multi-node run is not the simulator's"
import json, sys
run, sim = (json.load(open(p)) for p in sys.argv[1:3])
assert run["final_states"] == sim["final_states"], "multi-node run differs from qnash sim"
assert run["messages_lost"] == 0 and run["messages_duplicated"] == 0
print(f"multinode: lockstep run over 3 nodes equals qnash sim bit for bit (final_states); final error {run['final_error']:.4e}")
PY
cmp "$L/lockstep/trajectory.csv" "$L/sim/trajectory.csv" || die "trajectory.csv differs from qnash sim"
say "trajectory.csv identical to qnash sim"

# 2. an os-partition between node 2 and node 3 in real time (40 s at 10x: about 4 s). The
# coordinator is on node 1, so the rule (in node 2's namespace, matching only node 3's address)
# cuts the player links 1-2, 4-5 and 5-1 and nothing of the control plane.
scale=10
# Fixed ports (rank.sh's QNASH_PORT_BASE, for firewalls) are safe here: the namespaces are ours.
port_base=7100
id=$(QNASH_CLOCK=realtime QNASH_TIME_SCALE=$scale QNASH_ROUTE_TO=$bridge_ip QNASH_PORT_BASE=$port_base submit partition) || die "sbatch refused the partition job"
until=$((SECONDS + 30))
while [ ! -s "$L/partition/run.json" ]; do
    [ $SECONDS -lt $until ] || job_failed partition "no run.json (all players ready) within 30 s"
    case "$(job_state "$id")" in
        PENDING|CONFIGURING|RUNNING|"") sleep 0.1 ;;
        *) job_failed partition "it ended before all players were ready" ;;
    esac
done
cut_ns=$(ns 2)
cut_peer=$(node_ip 3)
sleep 0.5
nsenter --net="/run/netns/$cut_ns" nft -f - <<NFT
table inet qnash_cut {
    chain out { type filter hook output priority 0; ip daddr $cut_peer counter drop; }
    chain in { type filter hook input priority 0; ip saddr $cut_peer counter drop; }
}
NFT
cut_at=$(date +%s%N)
say "cut node2 <-> node3 (nft drop in $cut_ns against $cut_peer)"
sleep 1
# The counters prove the rule cut real traffic (a rule that matched nothing would pass anyway).
dropped=$(nsenter --net="/run/netns/$cut_ns" nft list table inet qnash_cut | sed -n 's/.*counter packets \([0-9]*\).*/\1/p' | awk '{s += $1} END {print s + 0}')
nsenter --net="/run/netns/$cut_ns" nft delete table inet qnash_cut
[ "${dropped:-0}" -gt 0 ] || die "the drop rule matched no packet: nothing was partitioned"
say "repaired node2 <-> node3 after $((($(date +%s%N) - cut_at) / 1000000)) ms; the rule dropped $dropped packets"
wait_job "$id" 60 || job_failed partition "it did not complete after the partition"
show_job partition
check_layout "$L/partition" "$L/partition.out" "$port_base" || job_failed partition "the layout is not what was asked for"
python3 - "$L/partition/summary.json" "$L/partition/run.json" "$(node_ip 2)" "$(node_ip 3)" <<'PY' || die "check 2: the partition was not recovered"
import json, sys
s = json.load(open(sys.argv[1]))
run = json.load(open(sys.argv[2]))
a, b = sys.argv[3:5]
at = {p["id"]: p["listen"].rsplit(":", 1)[0] for p in run["players"]}
cut = [e for e in s["per_edge"] if {at[e["from"]], at[e["to"]]} == {a, b}]
assert cut, "no link crossed the partition"
assert s["clock"] == "realtime", s["clock"]
checks = {
    "messages_lost": (s["messages_lost"], s["messages_lost"] == 0),
    "messages_duplicated": (s["messages_duplicated"], s["messages_duplicated"] == 0),
    "decoder_agreement": (s["decoder_agreement"], s["decoder_agreement"] == 1.0),
    "final_error": (s["final_error"], s["final_error"] <= 1e-4),
}
bad = {k: v for k, (v, ok) in checks.items() if not ok}
assert not bad, f"partition not recovered: {bad}"
late = sum(e["late"] for e in cut)
links = ", ".join(f"{e['from']}-{e['to']}" for e in cut)
print(f"multinode: partition across {links}: lost {s['messages_lost']}, duplicated {s['messages_duplicated']}, "
      f"decoder agreement {s['decoder_agreement']}, final error {s['final_error']:.3e}, "
      f"late frames on the cut links {late}, reconnects {s['reconnects']}, replayed {s['messages_replayed']}, resyncs {s['resyncs']}")
PY

# 3. the bandwidth figures of every directed edge equal those of one machine on loopback
"$qnash" run "$scenario" --quiet --out "$L/local" >/dev/null || die "qnash run on loopback failed"
python3 - "$L/lockstep/summary.json" "$L/local/summary.json" <<'PY' || die "check 3: the bandwidth differs from one machine"
import json, sys
multi, local = (json.load(open(p)) for p in sys.argv[1:3])
key = lambda s: {(e["from"], e["to"]): e for e in s["per_edge"]}
m, l = key(multi), key(local)
assert m.keys() == l.keys() and len(m) == 10, (sorted(m), sorted(l))
fields = ["messages", "payload_bits", "payload_bps", "wire_bytes", "wire_bps", "overhead_bits", "auth_bits"]
diff = [(k, f, m[k][f], l[k][f]) for k in sorted(m) for f in fields if m[k][f] != l[k][f]]
assert not diff, f"multi-node figures differ from one machine: {diff}"
# tcp_bytes_sent is TCP_INFO's bytes_sent: every byte handed to the network, the frames plus the
# handshake and control frames ((overhead_bits + auth_bits) / 8) and also every retransmitted byte. The first part must be equal;
# a retransmission (a tail-loss probe when an ACK is late on a loaded machine; seen on loopback
# too) adds a few bytes to one run and not the other, so allow RETRANS_MAX bytes an edge.
RETRANS_MAX = 32  # about 10 frames of 3 bytes out of 400, 2.4 % of an edge's 1346 bytes
def retrans(e):
    extra = e["tcp_bytes_sent"] - e["wire_bytes"] - (e["overhead_bits"] + e["auth_bits"]) // 8
    assert 0 <= extra <= RETRANS_MAX, f"edge {e['from']}->{e['to']}: tcp_bytes_sent {e['tcp_bytes_sent']} is not wire + handshake + <= {RETRANS_MAX}"
    return extra
exact = sum(m[k]["tcp_bytes_sent"] == l[k]["tcp_bytes_sent"] for k in m)
rm, rl = sum(retrans(e) for e in m.values()), sum(retrans(e) for e in l.values())
print(f"multinode: per-edge {', '.join(fields)} equal a single-machine qnash run on all {len(m)} directed edges")
print(f"multinode: tcp_bytes_sent equal on {exact} of {len(m)} edges; retransmitted bytes "
      f"(tcp_bytes_sent - wire - handshake, at most {RETRANS_MAX} an edge) multi-node {rm}, one machine {rl}")
PY
say "passed in $((SECONDS - started)) s"
