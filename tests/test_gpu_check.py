"""scripts/gpu_check.sh --dry-run: every stage of the GPU check runs at toy size on this CPU, writes its log
(and json) and its summary line, and the CUDA-only parts say why they skipped. A GPU run then only changes
the device, the sizes and the repeats."""

import json
import os
import re
import subprocess
import sys
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = [
    "1_env",
    "2_cuda_tests",
    "3_cuda_syncs",
    "4_bench",
    "5_train_memory",
    "6_fsdp2",
    "7_compiled",
    "8_rollout",
]
SKIPPED_ON_A_CPU = {  # stage -> the reasons it may state (LeRobot 0.6.1 has no FSDP2 launch; main has one)
    "2_cuda_tests": ("no CUDA device visible",),
    "6_fsdp2": ("is not main (no --parallelism)", "no CUDA: accelerate refuses FSDP2 on a CPU"),
}


def test_dry_run_runs_every_stage_and_records_each(tmp_path):
    out, pack = tmp_path / "gpu_check", tmp_path / "gpu_check.tgz"
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), "--dry-run", "--pack", str(pack), str(out)],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "PYTHON": sys.executable},
    )
    rows = [line.split("\t") for line in (out / "summary.txt").read_text().splitlines()]
    assert rows[0] == ["stage", "status", "exit", "seconds", "note"]
    stages = {row[0]: row for row in rows[1:-1]}
    assert list(stages) == STAGES, proc.stdout[-3000:]
    for name, (_, status, rc, _, note) in stages.items():
        log = (out / f"{name}.log").read_text()
        if name in SKIPPED_ON_A_CPU:
            assert status == "skipped" and rc == "77", (name, note, log[-2000:])
            assert any(reason in note for reason in SKIPPED_ON_A_CPU[name]), note
        else:
            assert (status, rc) == ("passed", "0"), (name, note, log[-3000:])
    assert rows[-1] == ["all", "passed"] and proc.returncode == 0, proc.stdout[-3000:]

    env = json.loads((out / "1_env.json").read_text())
    assert env["problems"] == [] and env["cuda_available"] is False and env["lerobot_policy_simvla"]
    assert env["precision_auto"].startswith("SimVLA trains ") and "on cpu (" in env["precision_auto"]
    tests_log = (out / "2_cuda_tests.log").read_text()
    # pytest's closing line: the 5 CUDA-graph and 3 bf16/compiled tests skipped, none ran
    assert re.search(r"^8 skipped, \d+ deselected", tests_log, re.M), tests_log[-2000:]
    syncs = json.loads((out / "3_cuda_syncs.json").read_text())
    assert syncs["tiny"] and syncs["syncs_total"] == 0 and "no CUDA" in syncs["note"]
    bench = json.loads((out / "4_bench.json").read_text())
    assert set(bench["rows"]) == {"SimVLA-S", "SimVLA-L", "SmolVLA"} and bench["repeats"] == 1
    for row in bench["rows"].values():
        assert row["fp32"]["median_s"] > 0 and row["bf16"]["median_s"] > 0 and row["action_shape"][0] == 1
    memory = json.loads((out / "5_train_memory.json").read_text())["train"]
    assert set(memory) == {"SimVLA-L bf16", "SimVLA-L bf16 checkpointing"}
    assert all(r["status"] == "ok" and len(r["steps_s"]) == 2 and r["peak_gb"] > 0 for r in memory.values())
    compiled = json.loads((out / "7_compiled.json").read_text())
    assert set(compiled["rows"]) == {"SimVLA-S compiled", "SmolVLA"}
    rollout = json.loads((out / "8_rollout.json").read_text())
    assert rollout["SmolVLA sync"]["status"].startswith("ok") and rollout["SmolVLA sync"]["actions"] > 0

    with tarfile.open(pack) as tar:  # what a GPU run cut off at its limit still brings back
        names = {Path(n).name for n in tar.getnames()}
    assert {"summary.txt", *(f"{s}.log" for s in STAGES)} <= names


def test_a_failed_stage_is_recorded_and_the_next_stages_still_run(tmp_path):
    """PYTHON=false: each chosen stage fails at once; the run goes on, lists each, and exits non-zero."""
    out = tmp_path / "gpu_check"
    proc = subprocess.run(
        [
            "bash",
            str(ROOT / "scripts" / "gpu_check.sh"),
            "--dry-run",
            "--only",
            "1_env,3_cuda_syncs",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHON": "false"},
    )
    rows = [line.split("\t") for line in (out / "summary.txt").read_text().splitlines()]
    assert [(r[0], r[1], r[2]) for r in rows[1:-1]] == [
        ("1_env", "failed", "1"),
        ("3_cuda_syncs", "failed", "1"),
    ]
    assert rows[-1] == ["all", "failed (2 stage(s))"] and proc.returncode == 1
    assert (out / "3_cuda_syncs.log").is_file() and not (out / "4_bench.log").exists()
