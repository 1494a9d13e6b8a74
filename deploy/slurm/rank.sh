#!/usr/bin/env bash
# One srun task of a qnash job: rank 0 is the coordinator, rank r >= 1 is player r.
# Usage (inside an allocation): srun -n $((N+1)) rank.sh RUN_DIR [SCENARIO] [--set key=value ...]
# RUN_DIR must be visible to every node (the coordinator writes its address there).
# Environment: QNASH (binary, default qnash on PATH), QNASH_SECRET_FILE (hex secret, mode 0600),
# QNASH_CLOCK (lockstep | realtime, default lockstep), QNASH_TIME_SCALE (real time only),
# QNASH_PORT_BASE (fixed ports for a firewall: the coordinator on BASE, player r on BASE + r;
# default 0, an ephemeral port each),
# and for the address to bind and advertise (see deploy/slurm/README.md), first that is set:
#   QNASH_LISTEN_HOST  this address, as given;
#   QNASH_ROUTE_TO     the source address this node uses to reach that address;
#   SLURM_LAUNCH_NODE_IPADDR (set by Slurm) the same, towards the node srun ran on;
#   otherwise the first address of `hostname -I`.
# In a job of more than one node a loopback address is refused: the other nodes could not reach it.
set -euo pipefail
run_dir=$1
shift
qnash=${QNASH:-qnash}
: "${SLURM_PROCID:?run this under srun}"

# The source address of the route to $1: on a multi-homed node, the interface that faces it.
route_src() {
    command -v ip >/dev/null || return 0
    ip -4 -o route get "$1" 2>/dev/null | sed -n 's/.* src \([0-9.]*\).*/\1/p' | head -n1
}

how=QNASH_LISTEN_HOST
host=${QNASH_LISTEN_HOST:-}
if [ -z "$host" ] && [ -n "${QNASH_ROUTE_TO:-}" ]; then
    how="route to QNASH_ROUTE_TO=$QNASH_ROUTE_TO"
    host=$(route_src "$QNASH_ROUTE_TO")
fi
if [ -z "$host" ] && [ -n "${SLURM_LAUNCH_NODE_IPADDR:-}" ]; then
    how="route to SLURM_LAUNCH_NODE_IPADDR=$SLURM_LAUNCH_NODE_IPADDR"
    host=$(route_src "$SLURM_LAUNCH_NODE_IPADDR")
fi
if [ -z "$host" ]; then
    how="hostname -I"
    host=$(hostname -I 2>/dev/null | awk '{print $1}')
fi
if [ -z "$host" ]; then
    how="fallback"
    host=127.0.0.1
fi
case "$host" in
    127.*|::1|localhost)
        if [ "${SLURM_JOB_NUM_NODES:-${SLURM_NNODES:-1}}" -gt 1 ]; then
            echo "rank.sh: rank $SLURM_PROCID on ${SLURMD_NODENAME:-?} would listen on loopback $host ($how)" \
                "in a job of ${SLURM_JOB_NUM_NODES:-$SLURM_NNODES} nodes; set QNASH_LISTEN_HOST or QNASH_ROUTE_TO" >&2
            exit 2
        fi ;;
esac
port=0
if [ -n "${QNASH_PORT_BASE:-}" ] && [ "$QNASH_PORT_BASE" != 0 ]; then
    case "$QNASH_PORT_BASE" in *[!0-9]*) echo "rank.sh: QNASH_PORT_BASE=$QNASH_PORT_BASE is not a number" >&2; exit 2 ;; esac
    port=$((QNASH_PORT_BASE + SLURM_PROCID))
    [ "$port" -le 65535 ] || { echo "rank.sh: port $port (QNASH_PORT_BASE + rank) is above 65535" >&2; exit 2; }
fi
# One line per rank in the job output, so an operator (and the multi-node self-test) can see
# which node each rank ran on and which address it chose.
echo "rank.sh: rank $SLURM_PROCID on node ${SLURMD_NODENAME:-?} listens on $host:$port ($how)" >&2

if [ "$SLURM_PROCID" = 0 ]; then
    exec "$qnash" coordinator "$@" --clock "${QNASH_CLOCK:-lockstep}" \
        ${QNASH_TIME_SCALE:+--time-scale "$QNASH_TIME_SCALE"} --listen "$host:$port" \
        --addr-file "$run_dir/coordinator.addr" --out "$run_dir"
else
    mkdir -p "$run_dir/logs"
    exec "$qnash" player --coordinator-file "$run_dir/coordinator.addr" --listen "$host:$port" \
        --log-file "$run_dir/logs/player-$SLURM_PROCID.log"
fi
