#!/usr/bin/env bash
# Every check that needs a CUDA GPU (CI has none), as stages, most important first. Each stage has its own
# time limit, writes NAME.log (and NAME.json where it measures) into the out dir as it ends, and adds its line
# to summary.txt; a failed stage does not stop the next. The exit status is 0 when every stage passed or was
# skipped (with its reason), 1 otherwise.
#
#   PYTHON=.venv/bin/python bash scripts/gpu_check.sh [--dry-run] [--pack FILE.tgz] [--only A,B] [out_dir]
#   (out_dir: default build/gpu_check/)
#
#   --dry-run      every stage at toy size on the CPU (tiny VLMs and heads, 1 repeat, few steps): the wiring
#                  is known to work; the CUDA tests and FSDP2 report as skipped. A few minutes on 2 cores.
#   --pack FILE    after every stage, also pack the out dir into FILE (a .tgz), so a run cut off at its limit
#                  still brings back what it finished (the device tool returns at most 8 files from $OUT).
#   --only A,B     run only these stages (names as below, e.g. a rerun of 7_compiled,8_rollout).
#   LEROBOT_MAIN_PATH=DIR  a folder holding LeRobot main (scripts/gpu_bundle.sh's install.sh makes one): the
#                  FSDP2 stage puts it first on PYTHONPATH; without it, that stage runs only if the installed
#                  LeRobot is main.
#
# Stages (docs/benchmarks.md, "The GPU check"): 1_env, 2_cuda_tests, 3_cuda_syncs, 4_bench, 5_train_memory,
# 6_fsdp2, 7_compiled, 8_rollout. A stage's exit 77 means skipped, its reason on the log's "SKIP:" line.
set -uo pipefail
cd "$(dirname "$0")/.."

DRY_RUN=0 PACK="" ONLY="" OUT_DIR=""
while [ $# -gt 0 ]; do
    case $1 in
        --dry-run) DRY_RUN=1 ;;
        --pack) PACK=$2; shift ;;
        --only) ONLY=,$2,; shift ;;
        -h | --help) sed -n '2,20p' "$0"; exit 0 ;;
        *) OUT_DIR=$1 ;;
    esac
    shift
done
OUT_DIR=${OUT_DIR:-build/gpu_check}  # ignored by git (/build/)
if [ -z "${PYTHON:-}" ]; then
    if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
mkdir -p "$OUT_DIR"
OUT_DIR=$(cd "$OUT_DIR" && pwd)
export PYTHON OUT_DIR DRY_RUN LEROBOT_MAIN_PATH=${LEROBOT_MAIN_PATH:-}
export OMP_WAIT_POLICY=PASSIVE PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 WANDB_MODE=disabled
# this checkout's package first, before a bundle's wheel of it (whose dist-info still lets LeRobot find it)
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

# What differs between the GPU run and the dry run: the device, the size, the repeats, the limits (s).
if [ "$DRY_RUN" = 1 ]; then
    export DEVICE=cpu TINY=--tiny REPEATS=1 PRECISIONS=fp32,bf16  # bf16 emulated on a CPU: seconds at toy size
    export BENCH_ROWS="SimVLA-S,SimVLA-L" COMPILED_ROWS="SimVLA-S compiled" ROLLOUT_RUNS="SmolVLA:sync"
    export ROLLOUT_FPS=10 ROLLOUT_S=3
    LIMITS=(60 300 120 300 300 60 420 300)
else
    export DEVICE=cuda TINY="" REPEATS=3 PRECISIONS=native  # bf16 where the card has it (docs/precision.md)
    export BENCH_ROWS="SimVLA-S,SimVLA-L,SimVLA-L cuda-graph" COMPILED_ROWS="SimVLA-S compiled,SimVLA-L compiled"
    export ROLLOUT_RUNS="SimVLA-L:sync,SimVLA-L:rtc,SmolVLA:sync,SmolVLA:rtc" ROLLOUT_FPS=30 ROLLOUT_S=10
    LIMITS=(60 300 180 300 300 240 480 300)
fi

skip() { echo "SKIP: $*"; exit 77; }

stage_env() {  # versions, and the ranges this package needs (reported, never aborting the run)
    nvidia-smi 2>/dev/null || echo "(no nvidia-smi)"
    "$PYTHON" - "$OUT_DIR/1_env.json" <<'EOF'
import importlib.metadata as md, json, os, sys
import torch
from packaging.version import Version

def version(name):
    try:
        return md.version(name)
    except md.PackageNotFoundError:
        return None

info = {name: version(name) for name in
        ("torch", "transformers", "lerobot", "lerobot_policy_simvla", "draccus", "datasets", "accelerate",
         "numpy", "tokenizers", "huggingface_hub", "av", "gymnasium")}
info |= {"python": sys.version.split()[0], "torch_cuda": torch.version.cuda,
         "cuda_available": torch.cuda.is_available(), "gpus": torch.cuda.device_count(),
         "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None}
needs = {"torch": (">=2.7", "<2.12"), "transformers": (">=5.4", "<5.6")}  # pyproject.toml
problems = []
for name, (low, high) in needs.items():
    v = info[name] and Version(Version(info[name]).base_version)
    if not v or not Version(low[2:]) <= v < Version(high[1:]):
        problems.append(f"{name} {info[name]} is outside {low},{high}")
if not info["lerobot_policy_simvla"]:
    problems.append("lerobot_policy_simvla is not installed (scripts/gpu_bundle.sh)")
if not info["cuda_available"] and os.environ["DRY_RUN"] != "1":
    problems.append("no CUDA device visible")
if info["lerobot_policy_simvla"]:  # what --policy.dtype=auto trains in on this device (docs/precision.md)
    from lerobot_policy_simvla.precision import choose_precision, probe_hardware
    info["precision_auto"] = choose_precision("auto", probe_hardware(os.environ["DEVICE"])).log
info["problems"] = problems
open(sys.argv[1], "w").write(json.dumps(info, indent=1))
print(json.dumps(info, indent=1))
sys.exit("; ".join(problems) if problems else 0)
EOF
}

stage_cuda_tests() {  # the CUDA-graph equivalence test, bf16 and the compiled path against fp32 eager
    local out rc reasons
    out=$(mktemp)
    "$PYTHON" -m pytest -q -rs -p no:cacheprovider tests/test_fast_paths.py -k "cuda_graph_replays or on_cuda" \
        2>&1 | tee "$out"
    rc=${PIPESTATUS[0]}
    if [ "$rc" = 0 ] && tail -n 1 "$out" | grep -q skipped && ! tail -n 1 "$out" | grep -q passed; then
        # "SKIPPED [5] tests/test_fast_paths.py:198: REASON" -> the distinct reasons
        reasons=$(grep '^SKIPPED' "$out" | sed 's/^SKIPPED \[[0-9]*\] [^ ]*: //' | sort -u | paste -sd '|')
        skip "every CUDA test skipped: ${reasons//|/; }"
    fi
    return "$rc"
}

stage_cuda_syncs() {  # the second chunk under torch.cuda.set_sync_debug_mode("warn"), every sync listed
    "$PYTHON" benchmarks/cuda_syncs.py --device "$DEVICE" $TINY --json "$OUT_DIR/3_cuda_syncs.json"
}

stage_bench() {  # eager and bf16 rows (and the CUDA-graph row) against SmolVLA in the same run
    "$PYTHON" benchmarks/bench.py --device "$DEVICE" --skip-train --repeats "$REPEATS" --rows "$BENCH_ROWS" \
        --precisions "$PRECISIONS" $TINY --json "$OUT_DIR/4_bench.json"
}

stage_train_memory() {  # 2 steps at batch 8, bf16, without and with gradient checkpointing: peak memory
    "$PYTHON" benchmarks/train_memory.py --device "$DEVICE" --steps 2 $TINY \
        --json "$OUT_DIR/5_train_memory.json"
}

stage_fsdp2() {  # LeRobot main's FSDP2 launch, 2 steps of the paper-default model, one process per GPU
    if [ -n "$LEROBOT_MAIN_PATH" ]; then export PYTHONPATH="$LEROBOT_MAIN_PATH${PYTHONPATH:+:$PYTHONPATH}"; fi
    local lerobot gpus work
    lerobot=$("$PYTHON" -c 'import lerobot.configs.train as t, lerobot as l
print(l.__version__, "parallelism" in t.TrainPipelineConfig.__dataclass_fields__)') || return
    [[ $lerobot == *True ]] || skip "LeRobot ${lerobot% *} is not main (no --parallelism); set LEROBOT_MAIN_PATH"
    [ "$DEVICE" = cuda ] || skip "no CUDA: accelerate refuses FSDP2 on a CPU (docs/distributed.md)"
    gpus=$("$PYTHON" -c 'import torch; print(torch.cuda.device_count())')
    [ "$gpus" -gt 1 ] || echo "note: $gpus GPU, so dp_shard=1: the launch runs, but nothing is sharded"
    work=$(mktemp -d)  # the paper-default VLM config (random weights) and a tiny LIBERO-shaped dataset
    "$PYTHON" -c "import sys; from pathlib import Path; sys.path[:0] = ['tests', 'benchmarks']
import common, conftest
common.build_assets(Path('$work')); conftest.write_dataset(Path('$work/data'))" || return
    "$PYTHON" -m torch.distributed.run --nproc_per_node="$gpus" -m lerobot.scripts.lerobot_train \
        --parallelism.dp_shard="$gpus" --policy.type=simvla --policy.vlm_model_name="$work/smolvlm_500m" \
        --policy.load_vlm_weights=false --policy.device=cuda --policy.push_to_hub=false \
        --dataset.repo_id=local/tiny --dataset.root="$work/data" --batch_size=8 --steps=2 --num_workers=0 \
        --wandb.enable=false --output_dir="$work/run"
}

stage_compiled() {  # compile_model=True rows (compiling takes minutes, hence last but one)
    if [ "$DRY_RUN" = 1 ]; then  # inductor's C++ compile of both precisions takes 4 min on 2 cores
        echo "dry run: TORCH_COMPILE_DISABLE=1, the rows run eager (tests/test_fast_paths.py compiles on a CPU)"
        export TORCH_COMPILE_DISABLE=1
    fi
    "$PYTHON" benchmarks/bench.py --device "$DEVICE" --skip-train --repeats "$REPEATS" --rows "$COMPILED_ROWS" \
        --precisions "$PRECISIONS" --profile "" $TINY --json "$OUT_DIR/7_compiled.json"
}

stage_rollout() {  # real lerobot-rollout runs on the fake robot (benchmarks/rollout.py) on $DEVICE
    "$PYTHON" - "$OUT_DIR/8_rollout.json" <<'EOF'
import json, os, shutil, sys, tempfile
from pathlib import Path
sys.path.insert(0, "benchmarks")
import common, rollout

env = os.environ
if not (rollout.BIN / "lerobot-rollout").exists():  # installed with --target: its bin/ is on PATH
    rollout.BIN = Path(shutil.which("lerobot-rollout")).parent
fps, duration = int(env["ROLLOUT_FPS"]), float(env["ROLLOUT_S"])
with tempfile.TemporaryDirectory(prefix="simvla_rollout_") as tmp:
    assets = common.build_assets(Path(tmp))
    if env["TINY"]:
        common.toy_vlms(assets)
    checkpoints = rollout.save_checkpoints(assets, Path(tmp))
    results = {}
    for run in env["ROLLOUT_RUNS"].split(","):
        label, mode = run.split(":")
        ckpt, extra = rollout.RUNS[label]
        flags = [*rollout.MODES[mode], *extra, f"--policy.device={env['DEVICE']}"]
        results[(label, mode)] = rollout.rollout(checkpoints[ckpt], flags, fps, duration, Path(tmp) / run)
        print(label, mode, {k: v for k, v in results[(label, mode)].items() if k != "log"}, flush=True)
info = common.machine_info(env["DEVICE"]) | {"load_avg_end": os.getloadavg()}
print(rollout.report(results, info, fps, duration))
json.dump({" ".join(k): v for k, v in results.items()}, open(sys.argv[1], "w"), indent=1)
sys.exit(0 if all(r["status"].startswith("ok") for r in results.values()) else 1)
EOF
}

export -f skip stage_env stage_cuda_tests stage_cuda_syncs stage_bench stage_train_memory stage_fsdp2 \
    stage_compiled stage_rollout

SUMMARY=$OUT_DIR/summary.txt
printf 'stage\tstatus\texit\tseconds\tnote\n' >"$SUMMARY"
FAILED=0

run_stage() {  # run_stage NAME LIMIT FUNCTION: FUNCTION under `timeout LIMIT`, into NAME.log, then summary
    local name=$1 limit=$2 fn=$3 start=$SECONDS rc status note
    local log=$OUT_DIR/$name.log
    if [ -n "$ONLY" ] && [[ $ONLY != *",$name,"* ]]; then return; fi
    echo "== $name: $fn (limit ${limit} s, $(date -u +%H:%M:%S) UTC)" | tee "$log"
    timeout --kill-after=15 "$limit" bash -c "$fn" >>"$log" 2>&1
    rc=$?
    case $rc in
        0) status=passed note="" ;;
        77) status=skipped note=$(grep -m1 '^SKIP: ' "$log" | cut -c7-) ;;
        124 | 137) status=timeout note="stopped at its limit of $limit s" ;;
        *) status=failed note=$(grep -v '^\s*$' "$log" | tail -n 1 | cut -c1-200) ;;
    esac
    [ "$status" = passed ] || [ "$status" = skipped ] || FAILED=$((FAILED + 1))
    printf '%s\t%s\t%s\t%s\t%s\n' "$name" "$status" "$rc" "$((SECONDS - start))" "$note" >>"$SUMMARY"
    echo "-> $name: $status (exit $rc, $((SECONDS - start)) s) $note"
    if [ -n "$PACK" ]; then tar czf "$PACK.part" -C "$OUT_DIR" . && mv "$PACK.part" "$PACK"; fi
}

echo "gpu_check: $([ "$DRY_RUN" = 1 ] && echo "dry run (toy size, CPU)" || echo "GPU run") into $OUT_DIR"
run_stage 1_env "${LIMITS[0]}" stage_env
run_stage 2_cuda_tests "${LIMITS[1]}" stage_cuda_tests
run_stage 3_cuda_syncs "${LIMITS[2]}" stage_cuda_syncs
run_stage 4_bench "${LIMITS[3]}" stage_bench
run_stage 5_train_memory "${LIMITS[4]}" stage_train_memory
run_stage 6_fsdp2 "${LIMITS[5]}" stage_fsdp2
run_stage 7_compiled "${LIMITS[6]}" stage_compiled
run_stage 8_rollout "${LIMITS[7]}" stage_rollout

RESULT=$([ $FAILED = 0 ] && echo passed || echo "failed ($FAILED stage(s))")
printf 'all\t%s\n' "$RESULT" >>"$SUMMARY"
if [ -n "$PACK" ]; then tar czf "$PACK.part" -C "$OUT_DIR" . && mv "$PACK.part" "$PACK"; fi
column -t -s $'\t' "$SUMMARY" 2>/dev/null || cat "$SUMMARY"
[ $FAILED = 0 ]
