"""The reading path: what a reader must follow from an observation to its action. The second predicted chunk
of an episode (the tiny two-camera checkpoint, `predict_action_chunk`) is traced with `sys.setprofile`; every
Python call whose frame lies in the package counts. A function is (file, name, first line), generator
expressions and lambdas included; its lines are its source lines. A file transition is a distinct (from, to)
pair of two consecutive counted calls, whatever other packages ran between them."""

import inspect
import sys
from pathlib import Path

import pytest
import torch
from conftest import make_batch, make_config

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.checks import check_batch

PACKAGE = str(Path(__import__("lerobot_policy_simvla").__file__).parent)


def trace_calls(fn) -> list:
    """The code objects of every call into the package while `fn` runs, in order."""
    calls = []

    def profile(frame, event, arg):
        if event == "call" and frame.f_code.co_filename.startswith(PACKAGE):
            calls.append(frame.f_code)

    sys.setprofile(profile)
    try:
        fn()
    finally:
        sys.setprofile(None)
    return calls


def reading_path(calls: list) -> dict:
    files = [Path(c.co_filename).name for c in calls]
    functions = {(Path(c.co_filename).name, c.co_name, c.co_firstlineno): c for c in calls}
    switches = [(a, b) for a, b in zip(files, files[1:], strict=False) if a != b]
    return {
        "functions": len(functions),
        "lines": sum(len(inspect.getsourcelines(c)[0]) for c in functions.values()),
        "files": sorted(set(files)),
        "transitions": sorted(set(switches)),
        "switches": len(switches),
        "names": sorted(functions),
    }


def test_the_second_chunk_reads_through_few_files(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm)).eval()
    batch = make_batch(batch_size=1)
    with torch.inference_mode():
        policy.predict_action_chunk(batch)  # the first chunk fills the caches
        path = reading_path(trace_calls(lambda: policy.predict_action_chunk(batch)))
    print(
        f"\nreading path of the second chunk: {path['functions']} functions, {path['lines']} lines, "
        f"{len(path['files'])} files {path['files']}, {len(path['transitions'])} transitions, "
        f"{path['switches']} switches"
    )
    for name in path["names"]:
        print("  ", *name)
    for t in path["transitions"]:
        print("  ", " → ".join(t))
    assert len(path["files"]) <= 4 and len(path["transitions"]) <= 5 and path["lines"] <= 380, path


def test_a_batch_is_checked_once_per_layout_and_again_when_it_changes(tiny_smolvlm, monkeypatch):
    """The structure checks are skipped only for a batch of a layout that passed them; a new shape, dtype or
    key is checked again, and fails with its message."""
    import lerobot_policy_simvla.modeling_simvla as modeling

    checked = []
    monkeypatch.setattr(modeling, "check_batch", lambda *a: (checked.append(1), check_batch(*a))[1])
    policy = SimVLAPolicy(make_config(tiny_smolvlm)).eval()
    batch = make_batch(batch_size=1)
    with torch.inference_mode():
        policy.predict_action_chunk(batch)
        policy.predict_action_chunk(batch | {"observation.state": batch["observation.state"] + 1})
        assert len(checked) == 1  # the same layout, other values
        with pytest.raises(ValueError, match=r"expected \(B, 8\)"):
            policy.predict_action_chunk(batch | {"observation.state": torch.zeros(1, 9)})
        image = (batch["observation.images.image"] * 255).to(torch.uint8)
        with pytest.raises(ValueError, match="dtype torch.uint8"):
            policy.predict_action_chunk(batch | {"observation.images.image": image})
        with pytest.raises(KeyError, match="unknown camera"):
            policy.predict_action_chunk(batch | {"observation.images.top": batch["observation.images.image"]})
        policy.predict_action_chunk(batch)  # the layout that last passed: not checked again
    assert len(checked) == 4
