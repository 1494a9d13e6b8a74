#!/usr/bin/env bash
# Run a qnash scenario as a Slurm job: rank 0 coordinates, ranks 1..N are the players
# (player id = SLURM_PROCID). Submit from the repository root with one task per player plus one:
#   sbatch -n 6 deploy/slurm/qnash.sbatch scenarios/paper-energy.toml
# Results go to results/slurm-$SLURM_JOB_ID/ (summary.json, CSVs, plots, logs).
#SBATCH --job-name=qnash
#SBATCH --overcommit
#SBATCH --output=qnash-%j.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
export QNASH=${QNASH:-$PWD/target/release/qnash}
run_dir=${RUN_DIR:-$PWD/results/slurm-${SLURM_JOB_ID:-local}}
mkdir -p "$run_dir"
rm -f "$run_dir/coordinator.addr"
# A per-job secret, handed to every rank through a 0600 file, never the command line.
export QNASH_SECRET_FILE=$run_dir/.secret
(umask 077 && od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$QNASH_SECRET_FILE")
# QNASH_KILL_ON_BAD_EXIT=0 keeps the other ranks running when one dies, so it can be restarted
# by hand (deploy/slurm/README.md, "When a node dies").
srun --overcommit --kill-on-bad-exit="${QNASH_KILL_ON_BAD_EXIT:-1}" deploy/slurm/rank.sh "$run_dir" "$@"
