"""The authors' LIBERO setting: a single-view conversion in the real LIBERO simulator through the real
`lerobot-eval`, and the MuJoCo that their numbers need.

Needs the `libero` extra (offline, as tests/test_libero.py sets it up; its sandbox fixture is reused).
"""

import json
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest
from conftest import run_cli
from packaging.requirements import Requirement
from test_convert import upstream_checkpoint
from test_libero import one_short_episode, sandbox  # noqa: F401  (sandbox: the offline LIBERO fixture)

PYPROJECT = Path(__file__).parents[1] / "pyproject.toml"
CAMERAS = ["observation.images.image", "observation.images.image2"]


@pytest.mark.usefixtures("sandbox")
def test_a_single_view_conversion_runs_in_lerobot_eval_with_one_view_reaching_the_vlm(
    tiny_smolvlm, tiny_dataset, tmp_path, monkeypatch
):
    """`simvla-convert --cameras image` with a LeRobot dataset's stats, then a plain `lerobot-eval
    --env.type=libero`: the env renders both cameras, the policy takes both, and only the agentview reaches
    the VLM, in one view slot."""
    src, _ = upstream_checkpoint(tmp_path / "upstream", tiny_smolvlm)
    out, probe = tmp_path / "converted", tmp_path / "views.jsonl"
    stats = tiny_dataset / "meta" / "stats.json"
    flags = ["--norm-stats", str(stats), "--cameras", "image", "--out", str(out), "--vlm", str(tiny_smolvlm)]
    convert = run_cli("simvla-convert", str(src), *flags)
    assert "assumed two views" not in convert.stdout
    monkeypatch.setenv("SIMVLA_VIEW_PROBE", str(probe))
    one_short_episode(out, tmp_path / "eval", "--discover_packages_path=simvla_view_probe")
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    chunks = [json.loads(line) for line in probe.read_text().splitlines()]
    assert len(chunks) == 2  # 10 steps, 5 actions executed per chunk: one VLM pass per chunk
    for chunk in chunks:
        assert chunk["batch_cameras"] == CAMERAS  # LIBERO delivered both cameras...
        assert chunk["vlm_views"] == 1 and chunk["image_mask"] is None  # ...one view reached the VLM


def test_the_libero_extra_pins_mujoco_below_3_4_and_the_installed_one_satisfies_it():
    """From MuJoCo 3.4 on, libero_spatial task 5's stored initial states settle differently (lerobot
    #4390), which moves LIBERO success rates: the `libero` extra must pin it, not rely on hf-libero's pin."""
    extra = tomllib.loads(PYPROJECT.read_text())["project"]["optional-dependencies"]["libero"]
    (pin,) = [r for r in map(Requirement, extra) if r.name == "mujoco"]
    assert "3.3.7" in pin.specifier and "3.4.0" not in pin.specifier
    installed = version("mujoco")
    assert installed in pin.specifier, (
        f"MuJoCo {installed} is installed, but LIBERO needs {pin} (docs/libero.md): pip install 'mujoco<3.4'"
    )
