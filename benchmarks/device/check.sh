#!/usr/bin/env bash
# The GPU check of issue 17, prepared to run in one call of the device tool (steps ≤ 495 s):
#
#   bash benchmarks/device/fetch_wheels.sh        # here, once: benchmarks/device/wheels/
#   run(command="bash benchmarks/device/check.sh", carry=["benchmarks/device/wheels"], timeout_s=560)
#   bash benchmarks/device/check.sh --cpu-dry-run # here (and in the tests): the same steps on
#                                                 # the CPU at tiny sizes; checks the script only
#
# There it installs the carried wheels next to the image's torch (--no-index --no-deps) and the
# project (--no-deps), then runs, each step under its own time limit, writing under $OUT:
#   env.json              versions, GPU name
#   cuda_tests.xml/.log   the CUDA cases of the test suite (they skip here)
#   sampler/              sampler_throughput.py --device cuda: 1e6 transitions, B 256 and 4096
#   reach/, push/         the recipe: FetchReach 2 epochs (device=cuda) and FetchPush 1 epoch
#                         (device=cuda buffer_device=cuda)
#   sync_count.json       host syncs and updates/s of the warm sample + update (B 256, 4864)
#   check.json            each step's exit status and seconds
# A failing step is recorded and the next one runs. torch 2.11 there is older than the 2.14 that
# torchrl 0.15's wheel was built against: if its C++ extension does not load, the PER cases fail
# and say so in their logs; EBP and uniform HER are pure torch.
set -uo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
dry=0
[[ ${1:-} == --cpu-dry-run ]] && dry=1
OUT=${OUT:-$(mktemp -d)}
mkdir -p "$OUT"
py=${PYTHON:-python3}
device=cuda
if (( dry )); then
    device=cpu
else
    "$py" -m pip install --quiet --no-index --no-deps benchmarks/device/wheels/*.whl \
        > "$OUT/install.log" 2>&1 || { echo "install failed: $OUT/install.log"; exit 1; }
    "$py" -m pip install --quiet --no-deps --no-build-isolation -e . >> "$OUT/install.log" 2>&1 \
        || { echo "project install failed: $OUT/install.log"; exit 1; }
fi
export RAY_USAGE_STATS_ENABLED=0
steps=()

step() {  # step NAME LIMIT_S COMMAND...: runs it, logs to $OUT/NAME.log, records status
    local name=$1 limit=$2 start rc
    shift 2
    start=$(date +%s)
    timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
    rc=$?
    steps+=("{\"name\": \"$name\", \"rc\": $rc, \"seconds\": $(( $(date +%s) - start ))}")
    echo "check: $name rc=$rc ($(( $(date +%s) - start )) s)"
}

step env 30 "$py" -c "
import json, platform, torch, torchrl, tensordict, mujoco, gymnasium_robotics, torchrl_ebp
info = dict(python=platform.python_version(), torch=torch.__version__,
            torchrl=torchrl.__version__, tensordict=tensordict.__version__,
            mujoco=mujoco.__version__, cuda=torch.cuda.is_available(),
            gpu=torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)
open('$OUT/env.json', 'w').write(json.dumps(info, indent=2) + '\n')
print(info)"

step cuda_tests 120 "$py" -m pytest -q -rs -p no:cacheprovider tests -k "cuda" \
    --junitxml="$OUT/cuda_tests.xml"

if (( dry )); then
    sampler=(--quick --device cpu)
    recipe_small=(cycles=2 batches=5 eval_episodes=2 buffer_size=5000)
    reach=(env=fetch_reach epochs=1 "${recipe_small[@]}")
    push=(env=fetch_push epochs=1 "${recipe_small[@]}")
    sync=(--quick)
else
    sampler=(--device cuda --sizes 1e6 --batch-sizes 256 4096 --repeats 5)
    reach=(env=fetch_reach epochs=2 cycles=10)
    push=(env=fetch_push epochs=1)
    sync=()
fi
step sampler 100 "$py" benchmarks/sampler_throughput.py "${sampler[@]}" --out "$OUT/sampler"
step reach 75 "$py" recipes/ddpg_her_ebp.py "${reach[@]}" device=$device run_dir="$OUT/reach"
step push 90 "$py" recipes/ddpg_her_ebp.py "${push[@]}" device=$device buffer_device=$device \
    run_dir="$OUT/push"
step sync_count 80 "$py" benchmarks/device/sync_count.py --device $device "${sync[@]}" \
    --out "$OUT"
rm -rf "$OUT"/reach/buffer "$OUT"/reach/checkpoint.pt "$OUT"/push/buffer "$OUT"/push/checkpoint.pt

joined=$(IFS=,; echo "${steps[*]}")
echo "{\"dry_run\": $( (( dry )) && echo true || echo false ), \"device\": \"$device\", \"steps\": [$joined]}" \
    > "$OUT/check.json"
echo "check: wrote $OUT/check.json"
