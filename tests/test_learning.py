"""`benchmarks/learning.py --quick` and `benchmarks/transfer.py --quick`: every stage of the head-to-head
(record, the lerobot-train runs, the lerobot-eval runs, the timing, the table) and of the transfer run at toy
size, through the real CLIs and the LIBERO simulator.

A few minutes on 2 CPU cores. Needs the `libero` and `bench` extras (LeRobot's SmolVLA).
"""

from __future__ import annotations

import contextlib
import json
import os

import learning
import pytest
import transfer


def test_wilson_interval_matches_the_closed_form():
    # 0/10 and 10/10: the rule-of-three-like bounds; 5/10: symmetric about 0.5
    assert learning.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert learning.wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert learning.wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    lo, hi = learning.wilson(3, 40)
    assert lo < 3 / 40 < hi


def test_a_resumed_trainings_loss_curve_continues_from_its_save(tmp_path):
    """A training that stopped after logging past its last save resumes from that save (train() marks it in
    the log): the curve keeps the first part up to the save, then the resumed part, each step once."""
    first = "".join(f"step:{s} loss:{s / 1000}\n" for s in range(100, 1500, 100))  # stopped after 1400
    resumed = "".join(f"step:{s} loss:{s / 100}\n" for s in range(1100, 1300, 100))
    log = tmp_path / "train.log"
    log.write_text(
        f"$ lerobot-train --log_freq=100\n{first}{learning.RESUMED} 1000\n$ lerobot-train\n{resumed}"
    )
    curve = learning.loss_curve(log)
    assert [s for s, _ in curve] == list(range(100, 1300, 100))
    assert dict(curve)[1000] == 1.0 and dict(curve)[1100] == 11.0  # the resumed part's, not the stopped one's


@contextlib.contextmanager
def offline_home(out):
    """HOME, LIBERO's config and the HF caches inside `out`, offline."""
    (out / "home").mkdir()
    with pytest.MonkeyPatch.context() as mp:
        for name, value in (
            ("HOME", str(out / "home")),
            ("LIBERO_CONFIG_PATH", str(out / "libero_config")),
            ("HF_HOME", str(out / "hf_home")),
            ("HF_LEROBOT_HOME", str(out / "hf_lerobot")),
            ("HF_HUB_OFFLINE", "1"),
            ("WANDB_MODE", "disabled"),
        ):
            mp.setenv(name, value)
        yield


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("learning")
    with offline_home(out):
        yield out / "run", learning.main(["--quick", "--out", str(out / "run")])


def test_quick_run_produces_every_stage(quick_run):
    out, results = quick_run
    tasks = results["tasks"]
    assert (out / "dataset" / "meta" / "info.json").is_file()
    attempts = json.loads((out / "record_attempts.json").read_text())
    assert {a["task_id"] for a in attempts if a["success"]} == set(tasks)  # a demo of every task
    for name in learning.TRAINED:
        checkpoint = out / "train" / learning.folder(name) / "checkpoints" / "last" / "pretrained_model"
        assert (checkpoint / "config.json").is_file()
        timing = results["policies"][name]["timing"]
        assert timing["train_step_s"] > 0 and timing["chunk_s"] > 0 and timing["trainable_params"] > 0
        assert results["policies"][name]["final_loss"] > 0
    assert set(results["policies"]) == {*learning.POLICIES, learning.FLOOR, *learning.VARIANTS}
    # the second run changes one setting each: in training (the saved config) or at evaluation (the log's
    # config, as lerobot-eval printed it)
    vlm_lr = out / "train" / learning.folder(learning.VLM_LR) / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((vlm_lr / "config.json").read_text())["vlm_lr_multiplier"] == 1.0
    replan_log = (out / f"eval_{learning.folder(learning.REPLAN)}.log").read_text()
    assert "'n_action_steps': 1," in replan_log and "'n_action_steps': 5," not in replan_log
    assert (
        results["policies"][learning.REPLAN]["timing"]["action_s"]
        == results["policies"]["SimVLA"]["timing"]["chunk_s"]
    )
    assert json.loads((out / "results.json").read_text()) == results
    # the SmolVLA baseline trains its VLM: frozen random features would be no baseline
    smolvla = out / "train" / "SmolVLA" / "checkpoints" / "last" / "pretrained_model" / "config.json"
    smolvla = json.loads(smolvla.read_text())
    assert smolvla["train_expert_only"] is False and smolvla["freeze_vision_encoder"] is False
    # the capacity-matched SmolVLA: its own flags plus a wider expert, within 2x of SimVLA's trainable weights
    wide = out / "train" / learning.folder(learning.WIDE) / "checkpoints" / "last" / "pretrained_model"
    wide = json.loads((wide / "config.json").read_text())
    assert wide["expert_width_multiplier"] == 6 and wide["train_expert_only"] is False
    params = {n: results["policies"][n]["timing"]["trainable_params"] for n in ("SimVLA", learning.WIDE)}
    assert params["SimVLA"] / 2 < params[learning.WIDE] < 2 * params["SimVLA"]
    curve = results["policies"]["SimVLA"]["loss_curve"]
    assert [step for step, _ in curve] == [2, 4] and curve[-1][1] == results["policies"]["SimVLA"][
        "final_loss"
    ]
    assert (out / "results.png").stat().st_size > 0


def test_the_table_is_computed_from_the_eval_results(quick_run):
    out, results = quick_run
    for name, r in results["policies"].items():
        info = json.loads((out / "eval" / learning.folder(name) / "eval_info.json").read_text())
        per_task = {str(t["task_id"]): t["metrics"]["successes"] for t in info["per_task"]}
        assert r["per_task"] == {t: [sum(s), len(s)] for t, s in per_task.items()}
    # Rewrite one policy's eval result: the table (every other stage cached) must follow it.
    eval_info = out / "eval" / "ACT" / "eval_info.json"
    info = json.loads(eval_info.read_text())
    for task in info["per_task"]:
        task["metrics"]["successes"] = [True] * len(task["metrics"]["successes"])
    eval_info.write_text(json.dumps(info))
    timed = os.path.getmtime(out / "timing.json")
    again = learning.main(["--quick", "--out", str(out)])
    act = again["policies"]["ACT"]
    assert act["overall"] == 1.0 and act["overall_ci95"] == list(
        learning.wilson(act["episodes"], act["episodes"])
    )
    assert again["policies"]["SimVLA"] == results["policies"]["SimVLA"]
    assert os.path.getmtime(out / "timing.json") == timed  # cached stages are not re-run


def test_a_cached_run_with_other_settings_is_refused(quick_run):
    out, _ = quick_run
    with pytest.raises(SystemExit, match="other settings.*Pass a new --out"):
        learning.main(["--quick", "--out", str(out), "--steps", "5"])


def test_quick_transfer_run(tmp_path):
    """Pretrain, three fine-tune rows and four evaluations on the held-out task; the one-camera row goes
    through the new-embodiment path, which logs what it adapted."""
    with offline_home(tmp_path):
        results = transfer.main(["--quick", "--out", str(tmp_path / "run")])
    out, task = tmp_path / "run", results["settings"]["task"]
    assert set(results["rows"]) == set(transfer.ROWS)
    for name, folder in transfer.ROWS.items():
        info = json.loads((out / "eval" / folder / "eval_info.json").read_text())
        assert [t["task_id"] for t in info["per_task"]] == [task]  # the held-out task only
        assert results["rows"][name]["episodes"] == results["settings"]["eval_episodes"]
    held_out = json.loads((out / "record_held_out.json").read_text())
    assert {a["task_id"] for a in held_out} == {task}
    assert min(a["init_state"] for a in held_out) >= results["settings"]["eval_episodes"]  # unseen episodes
    pretrained = out / "train" / "pretrain" / "checkpoints" / "last" / "pretrained_model"

    def run(folder, name):
        return json.loads(
            (out / "train" / folder / "checkpoints" / "last" / "pretrained_model" / name).read_text()
        )

    for name in (transfer.PRETRAINED, transfer.ONE_CAMERA):  # fine-tuned from the pretraining checkpoint
        assert run(transfer.ROWS[name], "train_config.json")["policy"]["pretrained_path"] == str(pretrained)
    assert run("scratch", "train_config.json")["policy"]["pretrained_path"] is None
    one_camera = run(transfer.ROWS[transfer.ONE_CAMERA], "config.json")["input_features"]
    assert transfer.DROPPED not in one_camera and "observation.images.image" in one_camera
    assert len(results["adapted"]) == 1 and "cameras 2 → 1" in results["adapted"][0]
    assert all(r["loss_curve"] for n, r in results["rows"].items() if n != transfer.ZERO_SHOT)
    assert (out / "results.png").stat().st_size > 0
    assert json.loads((out / "results.json").read_text()) == results
