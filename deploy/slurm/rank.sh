#!/usr/bin/env bash
# One srun task of a qnash job: rank 0 is the coordinator, rank r >= 1 is player r.
# Usage (inside an allocation): srun -n $((N+1)) rank.sh RUN_DIR [SCENARIO] [--set key=value ...]
# RUN_DIR must be visible to every node (the coordinator writes its address there).
# Environment: QNASH (binary, default qnash on PATH), QNASH_SECRET_FILE (hex secret, mode 0600),
# QNASH_LISTEN_HOST (address to bind and advertise; default this node's first address),
# QNASH_CLOCK (lockstep | realtime, default lockstep).
set -euo pipefail
run_dir=$1
shift
qnash=${QNASH:-qnash}
host=${QNASH_LISTEN_HOST:-$(hostname -I 2>/dev/null | awk '{print $1}')}
host=${host:-127.0.0.1}
: "${SLURM_PROCID:?run this under srun}"
if [ "$SLURM_PROCID" = 0 ]; then
    exec "$qnash" coordinator "$@" --clock "${QNASH_CLOCK:-lockstep}" --listen "$host:0" \
        --addr-file "$run_dir/coordinator.addr" --out "$run_dir"
else
    mkdir -p "$run_dir/logs"
    exec "$qnash" player --coordinator-file "$run_dir/coordinator.addr" --listen "$host:0" \
        --log-file "$run_dir/logs/player-$SLURM_PROCID.log"
fi
