"""Deployment paths (docs/deployment.md): Real-Time Chunking, LoRA fine-tuning, missing cameras, the
compile flag rollout sets, and the model card. The real lerobot-rollout runs are in test_rollout.py, the
async policy server in test_policy_server.py."""

import dataclasses
import json

import pytest
import torch
from conftest import (
    TRAINED_CHECKPOINT,
    make_batch,
    make_config,
    render_card,
    run_cli,
    tiny_policy_flags,
    tiny_policy_of,
    train_two_steps,
)
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.vlm import image_stats, views_to_pixels


def tiny_policy(vlm_dir, **overrides) -> SimVLAPolicy:
    torch.manual_seed(0)
    return SimVLAPolicy(make_config(vlm_dir, **overrides)).eval()


def enable_rtc(policy: SimVLAPolicy, **rtc) -> SimVLAPolicy:
    """What lerobot-rollout --inference.type=rtc does to a loaded policy."""
    policy.config.rtc_config = RTCConfig(**rtc)
    policy.init_rtc_processor()
    return policy


# --- Real-Time Chunking ---------------------------------------------------------------------------------
def rtc_distances(policy: SimVLAPolicy, delay: int) -> tuple[float, float]:
    """Mean |new chunk's first `delay` actions − previous chunk's leftover|, guided and unguided, at one
    observation and one noise; the leftover is 2-D (T, d_a), as lerobot-rollout's queue hands it over."""
    batch = make_batch(batch_size=1)
    previous = policy.predict_action_chunk(batch, noise=torch.randn(1, 10, 7))
    leftover = previous[0, 5:]  # the 5 actions not executed (n_action_steps = 5)
    noise = torch.randn(1, 10, 7)
    unguided = policy.predict_action_chunk(batch, noise=noise)
    enable_rtc(policy, execution_horizon=5)
    guided = policy.predict_action_chunk(
        batch, noise=noise, inference_delay=delay, prev_chunk_left_over=leftover
    )
    far = (unguided[0, :delay] - leftover[:delay]).abs().mean().item()
    near = (guided[0, :delay] - leftover[:delay]).abs().mean().item()
    return near, far


@pytest.mark.parametrize(
    "fast",
    [{}, {"compile_model": True}, {"compile_model": True, "inference_bf16": True}],
    ids=["eager", "compiled_model", "compiled_model_bf16"],  # the mutation run deselects "compiled_model"
)
@pytest.mark.usefixtures("bf16_native")
def test_rtc_guidance_pulls_the_delayed_actions_onto_the_leftover(tiny_smolvlm, fast):
    policy = tiny_policy(tiny_smolvlm, **fast)
    assert policy.supports_rtc()
    near, far = rtc_distances(policy, delay=2)
    print(f"RTC distance to the leftover ({fast}): guided {near:.4f}, unguided {far:.4f}")
    assert near * 10 < far, (near, far)


def test_an_explicit_execution_horizon_overrides_the_rtc_configs(tiny_smolvlm):
    """predict_action_chunk passes the caller's execution_horizon on; LeRobot's falls back to rtc_config's."""
    policy = enable_rtc(tiny_policy(tiny_smolvlm), execution_horizon=8)
    batch, noise, leftover = make_batch(batch_size=1), torch.randn(1, 10, 7), torch.zeros(8, 7)

    def chunk(horizon):
        return policy.predict_action_chunk(
            batch, noise=noise, inference_delay=2, prev_chunk_left_over=leftover, execution_horizon=horizon
        )

    assert torch.equal(chunk(8), chunk(None))  # None: the config's 8
    assert not torch.allclose(chunk(8), chunk(3))  # 3: guidance fades out over fewer actions


def test_rtc_off_or_without_a_leftover_gives_the_plain_actions(tiny_smolvlm):
    policy, batch, noise = tiny_policy(tiny_smolvlm), make_batch(), torch.randn(2, 10, 7)
    plain = policy.predict_action_chunk(batch, noise=noise)
    assert policy.rtc_processor is None
    enable_rtc(policy, enabled=False)
    off = policy.predict_action_chunk(
        batch, noise=noise, inference_delay=2, prev_chunk_left_over=plain[:, 5:]
    )
    enable_rtc(policy)
    first_chunk = policy.predict_action_chunk(
        batch, noise=noise, inference_delay=0, prev_chunk_left_over=None
    )
    assert torch.equal(off, plain) and torch.equal(first_chunk, plain)


def test_rtc_refuses_select_action_and_cuda_graph(tiny_smolvlm):
    policy = enable_rtc(tiny_policy(tiny_smolvlm))
    with pytest.raises(ValueError, match="select_action does not run Real-Time Chunking"):
        policy.select_action(make_batch())
    with pytest.raises(ValueError, match="cuda_graph=True cannot run with Real-Time Chunking"):
        make_config(tiny_smolvlm, cuda_graph=True, rtc_config=RTCConfig())
    with pytest.raises(ValueError, match="execution_horizon=20 exceeds chunk_size=10"):
        enable_rtc(tiny_policy(tiny_smolvlm), execution_horizon=20)
    graphed = SimVLAPolicy(make_config(tiny_smolvlm, cuda_graph=True))
    with pytest.raises(ValueError, match="cuda_graph=True cannot run with Real-Time Chunking"):
        enable_rtc(graphed)


# --- one compile flag -----------------------------------------------------------------------------------
def test_compile_model_is_the_flag(tiny_smolvlm):
    compiled, plain = tiny_policy(tiny_smolvlm, compile_model=True), tiny_policy(tiny_smolvlm)
    assert compiled.sample_actions._torchdynamo_orig_callable == compiled.model.sample_actions  # compiled
    assert plain.sample_actions == plain.model.sample_actions  # the bound method itself


# --- cameras missing from an observation ---------------------------------------------------------------
def test_missing_cameras_leave_empty_views_masked_out_of_the_vlm(tiny_smolvlm, monkeypatch):
    batch = make_batch()
    del batch["observation.images.image2"]
    with pytest.raises(KeyError, match="--policy.empty_cameras=1"):
        tiny_policy(tiny_smolvlm).prepare_inputs(batch)
    policy = tiny_policy(tiny_smolvlm, empty_cameras=1)
    assert policy.config.view_keys == [
        "observation.images.image",
        "observation.images.image2",
        "observation.images.empty_camera_0",
    ]
    inputs = policy.prepare_inputs(batch)  # image2 missing; empty_camera_0 always empty
    assert inputs.image_mask.tolist() == [[True, False, False]] * 2
    # The empty slots never reach the vision tower: one view per sample is encoded, not three.
    encoded = []
    view_tokens = policy.model.vlm.view_tokens
    monkeypatch.setattr(
        policy.model.vlm, "view_tokens", lambda px: encoded.append(len(px)) or view_tokens(px)
    )
    noise = torch.randn(2, policy.config.chunk_size, policy.config.action_dim)
    with torch.no_grad():
        actions = policy.model.sample_actions(inputs, noise)
        assert encoded == [2]
        # ... and the actions are bit for bit those of encoding the empty slots as black views, masked out
        # (what the model did before it skipped them)
        black = tuple(torch.zeros_like(inputs.views[0]) if v is None else v for v in inputs.views)
        assert torch.equal(
            policy.model.sample_actions(dataclasses.replace(inputs, views=black), noise), actions
        )
        assert encoded == [2, 6]
    # The VLM's tokens for the present view and the text do not depend on what the masked views hold.
    vlm, images = policy.model.vlm, views_to_pixels(black, policy.config, *image_stats(policy.config))
    noisy = images.clone()
    noisy[:, 1:] = torch.randn_like(noisy[:, 1:])
    z, mask = vlm(images, inputs.image_mask, inputs.input_ids, inputs.text_mask)
    z_noisy, _ = vlm(noisy, inputs.image_mask, inputs.input_ids, inputs.text_mask)
    assert torch.allclose(z[mask], z_noisy[mask], atol=1e-5)
    per_view = (mask.shape[1] - inputs.input_ids.shape[1]) // 3
    assert mask[:, :per_view].all() and not mask[:, per_view : 3 * per_view].any()  # the head's mask too


def test_train_and_predict_with_a_camera_missing(tiny_smolvlm):
    policy = tiny_policy(tiny_smolvlm, empty_cameras=1).train()
    batch = make_batch()
    del batch["observation.images.image2"]
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss)
    assert policy.model.head.action_encoder.weight.grad.abs().sum() > 0
    actions = policy.eval().predict_action_chunk(batch)
    assert actions.shape == (2, 10, 7) and torch.isfinite(actions).all()
    with pytest.raises(KeyError, match="at least one camera must be present"):
        policy.predict_action_chunk({k: v for k, v in batch.items() if "image" not in k})


# --- model card -----------------------------------------------------------------------------------------
def test_model_card_names_the_vlm_as_base_model_and_describes_the_head(tiny_smolvlm, monkeypatch):
    monkeypatch.setattr("huggingface_hub.ModelCard.validate", lambda self, *a, **k: None)  # an online service
    policy = tiny_policy(tiny_smolvlm, tags=["libero"])
    card = render_card(policy)
    assert card.data.base_model is None  # the VLM came from a local folder: no hub model to name
    policy.config.vlm_model_name = "HuggingFaceTB/SmolVLM-500M-Instruct"
    card = render_card(policy)
    assert card.data.base_model == "HuggingFaceTB/SmolVLM-500M-Instruct"
    assert "base_model: HuggingFaceTB/SmolVLM-500M-Instruct" in str(card)  # the card's YAML header
    assert {"robotics", "lerobot", "simvla", "libero"} <= set(card.data.tags)
    assert "concat, hidden 32, depth 2, heads 4" in card.text and "images 64 px" in card.text


def test_model_card_keeps_lerobots_card_and_adds_simvlas(tiny_smolvlm, tiny_dataset, monkeypatch):
    """LeRobot's card (license, dataset, training table) with SimVLA's section appended, not replacing it."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    monkeypatch.setattr("huggingface_hub.ModelCard.validate", lambda self, *a, **k: None)
    meta = LeRobotDatasetMetadata("local/tiny", root=tiny_dataset)
    card = render_card(tiny_policy(tiny_smolvlm, license="mit"), dataset_meta=meta, steps=12345)
    assert card.data.license == "mit" and card.data.datasets == "local/tiny"
    assert "| Training steps | 12345 |" in card.text  # LeRobot's part, from cfg
    assert f"**Episodes:** {meta.total_episodes}" in card.text  # LeRobot's part, from dataset_meta
    assert "## SimVLA" in card.text and "`local/tiny`" in card.text
    assert card.text.count("## SimVLA") == 1


# --- LoRA / PEFT ----------------------------------------------------------------------------------------
# per policy type: the VLM's language model that gets adapters (SimVLA 2.0 has none), and the modules trained
# fully (PEFT's modules_to_save): the action I/O, the VLM→head projection, SimVLA 2.0's random text embedding
LORA = {
    "simvla": ("text_model", {"action_encoder", "action_decoder", "context_proj"}),
    "simvla2": (None, {"action_encoder", "action_decoder", "context_proj", "text_embedding"}),
}


@pytest.mark.parametrize("policy_type", sorted(LORA))
def test_lora_defaults_target_attention_and_train_the_action_io_fully(policy_type, request, tmp_path):
    torch.manual_seed(0)
    policy = tiny_policy_of(policy_type, request, vlm_freeze_steps=1).eval()
    policy.config.pretrained_path = str(tmp_path)  # PEFT refuses to wrap a policy trained from scratch
    peft_policy = policy.wrap_with_peft(peft_cli_overrides={"method_type": "LORA", "r": 4})
    trainable = {n for n, p in peft_policy.named_parameters() if p.requires_grad}
    language_model, fully_trained = LORA[policy_type]
    vlm_adapters = [n for n in trainable if ".vlm." in n and "lora_A" in n]
    if language_model:  # the adapters of the VLM: in its language model's attention
        assert any("q_proj" in n for n in vlm_adapters)
        assert all(f"{language_model}." in n for n in vlm_adapters)
    else:  # SimVLA 2.0 has no language model, and its vision tower stays frozen
        assert not vlm_adapters
    assert any("head.blocks.0.attn.qkv.lora_A" in n for n in trainable)
    assert not any("vision_model" in n for n in trainable)
    saved = {n.split(".modules_to_save.")[0].rsplit(".", 1)[-1] for n in trainable if "modules_to_save" in n}
    assert saved == fully_trained
    assert not any("lora" not in n and "modules_to_save" not in n for n in trainable)  # base frozen
    # The freeze schedule (vlm_freeze_steps=1) pauses the adapters for one step, then restores exactly
    # what PEFT made trainable: never a frozen base weight.
    peft_policy.train()
    for _ in range(2):
        peft_policy.forward(make_batch())
    assert {n for n, p in peft_policy.named_parameters() if p.requires_grad} == trainable


@pytest.mark.parametrize("policy_type", sorted(LORA))
def test_lerobot_train_lora_then_lerobot_eval_loads_the_adapter(
    policy_type, request, tiny_dataset, tiny_smolvlm, tmp_path
):
    checkpoint = request.getfixturevalue(TRAINED_CHECKPOINT[policy_type])
    adapter = train_two_steps(
        tmp_path / "lora",
        f"--policy.path={checkpoint}",
        *[f for f in tiny_policy_flags(tiny_smolvlm) if f.startswith(("--policy.device", "--policy.push"))],
        "--peft.method_type=LORA",
        "--peft.r=4",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}",
    )
    assert (adapter / "adapter_config.json").is_file() and (adapter / "adapter_model.safetensors").is_file()
    adapter_config = json.loads((adapter / "adapter_config.json").read_text())
    assert set(adapter_config["modules_to_save"]) == LORA[policy_type][1]
    run_cli(
        "lerobot-eval",
        f"--policy.path={adapter}",
        "--policy.device=cpu",
        "--env.type=dataset_replay",
        "--env.repo_id=local/tiny",
        f"--env.root={tiny_dataset}",
        "--env.episodes=[1]",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={tmp_path / 'eval'}",
    )
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
