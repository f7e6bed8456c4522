#!/usr/bin/env bash
# HER parity (issue 36): the bare DDPG + HER on FetchPush-v4 to 300k env steps (60 epochs), seeds
# 1-5 with the recipe's Xavier init and 3 seeds with PyTorch's default init, two lanes side by
# side at nice 19 and one thread each. Every run checkpoints each epoch and resumes from it, so
# running this again (a new session) continues every run where it stopped; a run that holds its
# lock (this script already running) is skipped. Logs: RUNS/<arm>/seedK/{scalars,summary.json}.
#   mkdir -p ~/runs/parity && cp benchmarks/parity_chain.sh ~/runs/parity/chain.sh
#   nohup bash ~/runs/parity/chain.sh > ~/runs/parity/chain.log 2>&1 &
#   nohup bash ~/runs/parity/chain.sh "bare:5" "bare_init_default:3" > ~/runs/parity/chain.log 2>&1 &
#   bash benchmarks/parity_chain.sh export results_parity/fetch_push   # copy logs to commit
# Each argument is one lane: its ARM:SEED jobs, space-separated, run in turn; without arguments
# the two default lanes below. Run the copy in ~/runs/parity, not this file: bash reads a
# script as it runs, so editing a running one breaks it.
set -u
REPO=${REPO:-/work/main}  # the project's work tree (laid anew each session, at the same path)
RUNS=${RUNS:-$HOME/runs/parity}
EPOCHS=${EPOCHS:-60}
VENV=${VENV:-$HOME/venv}  # the project's venv (pip install -c constraints.txt -e '.[dev]')
# shellcheck disable=SC1091
[ -f "$VENV/bin/activate" ] && source "$VENV/bin/activate"
mkdir -p "$RUNS"

if [ "${1:-}" = export ]; then  # logs and summaries only: never checkpoints
    dest=${2:?export DEST}
    for run in "$RUNS"/*/seed*; do
        [ -f "$run/summary.json" ] || continue
        out="$dest/$(basename "$(dirname "$run")")/$(basename "$run")"
        mkdir -p "$out"
        cp -r "$run/scalars" "$run/summary.json" "$out/"
    done
    exit 0
fi

run() {  # run ARM SEED: one run to EPOCHS, resumed from its checkpoint if it has one
    local arm=$1 seed=$2 init=xavier
    [ "$arm" = bare_init_default ] && init=default
    flock -n "$RUNS/$arm-seed$seed.lock" \
        nice -n 19 python "$REPO/benchmarks/bare_ddpg_her.py" --env FetchPush-v4 --seed "$seed" \
        --epochs "$EPOCHS" --threads 1 --init "$init" --out "$RUNS/$arm/seed$seed" \
        >> "$RUNS/$arm-seed$seed.log" 2>&1
    local rc=$?
    echo "$(date -u +%FT%TZ) $arm seed $seed: exit $rc"
}
lane() { for job in "$@"; do run "${job%:*}" "${job#*:}"; done; }

[ $# -gt 0 ] || set -- "bare:1 bare:3 bare:5 bare_init_default:2" \
    "bare:2 bare:4 bare_init_default:1 bare_init_default:3"
set -f  # a lane's words are jobs, never file patterns
for jobs in "$@"; do
    for job in $jobs; do  # every job checked before any lane starts: a typo runs nothing
        [[ $job =~ ^(bare|bare_init_default):[0-9]+$ ]] || {
            echo "parity_chain.sh: job '$job': expected ARM:SEED, ARM bare or bare_init_default" >&2
            exit 2
        }
    done
done
for jobs in "$@"; do
    # shellcheck disable=SC2086  # one word per job
    lane $jobs &
done
wait
