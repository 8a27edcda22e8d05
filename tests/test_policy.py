"""SimVLAPolicy on tiny VLMs of the real architectures (Idefics3/SmolVLM, Florence-2)."""

import copy

import pytest
import torch
from conftest import make_batch, make_config

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.processor_simvla import make_simvla_pre_post_processors
from lerobot_policy_simvla.vlm import image_stats, views_to_pixels


@pytest.fixture
def policy(tiny_smolvlm):
    torch.manual_seed(0)
    return SimVLAPolicy(make_config(tiny_smolvlm)).eval()


def count_vlm_calls(policy):
    calls = []
    original = policy.model.vlm.forward

    def counting(*a, **k):
        calls.append(1)
        return original(*a, **k)

    policy.model.vlm.forward = counting
    return calls


def test_vlm_runs_once_per_chunk_and_queue_replans_every_n_action_steps(policy):
    calls = count_vlm_calls(policy)
    batch = make_batch()
    noise = torch.randn(2, 10, 7)
    chunk = policy.predict_action_chunk(batch, noise=noise)
    assert chunk.shape == (2, 10, 7) and len(calls) == 1  # one VLM pass for 10 Euler steps
    policy.reset()
    executed = [policy.select_action(batch, noise=noise) for _ in range(policy.config.n_action_steps)]
    assert len(calls) == 2  # first select_action planned, the next 4 were served from the queue
    assert torch.allclose(torch.stack(executed, 1), chunk[:, : policy.config.n_action_steps], atol=1e-6)
    policy.select_action(batch, noise=noise)
    assert len(calls) == 3  # queue exhausted: re-plan


def test_reset_clears_the_queue(policy):
    batch = make_batch()
    first = policy.select_action(batch, noise=torch.zeros(2, 10, 7))
    policy.reset()
    other = policy.select_action(batch, noise=torch.ones(2, 10, 7))
    assert not torch.allclose(first, other)  # a fresh plan, not the previous episode's queued action


def test_batch_is_not_mutated(policy):
    batch = make_batch()
    before = copy.deepcopy(batch)
    policy.train()
    policy.forward(batch)
    policy.eval()
    policy.select_action(batch)
    policy.predict_action_chunk(batch)
    assert batch.keys() == before.keys()
    for k, v in before.items():
        assert torch.equal(batch[k], v) if isinstance(v, torch.Tensor) else batch[k] == v


def test_forward_reduction_none_and_uses_the_padding_mask(policy):
    """policy.eval() turns dropout off, so with the same seed both passes draw identical noise and t."""
    batch = make_batch(batch_size=2)
    torch.manual_seed(1)
    per_sample, _ = policy.forward(batch, reduction="none")
    torch.manual_seed(1)
    mean, _ = policy.forward(batch)
    assert per_sample.shape == (2,) and torch.allclose(per_sample.mean(), mean)
    padded = dict(batch, action_is_pad=batch["action_is_pad"].clone())
    padded["action_is_pad"][1, 5:] = True
    torch.manual_seed(1)
    per_sample_padded, _ = policy.forward(padded, reduction="none")
    assert torch.allclose(per_sample_padded[0], per_sample[0])
    assert not torch.allclose(per_sample_padded[1], per_sample[1])


def test_noise_seed_makes_episodes_reproducible(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, noise_seed=7)).eval()
    batch = make_batch()
    torch.manual_seed(0)
    a = policy.predict_action_chunk(batch)
    policy.reset()
    torch.manual_seed(123)  # the global RNG no longer matters
    b = policy.predict_action_chunk(batch)
    assert torch.equal(a, b)


def test_save_and_from_pretrained_give_identical_actions(policy, tmp_path, tiny_smolvlm):
    policy.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "vlm" / "config.json").is_file()
    assert (tmp_path / "ckpt" / "vlm" / "tokenizer.json").is_file()
    loaded = SimVLAPolicy.from_pretrained(tmp_path / "ckpt")
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise)
    )
    assert not loaded.training


def test_a_checkpoint_pads_its_instructions_on_the_side_it_trained_with(saved_policy_dir, tmp_path):
    """The tokenizer is held to the config's tokenizer_padding_side (default right, the authors'), whatever
    the checkpoint's vlm/tokenizer_config.json says: edited to left padding, it predicts the same actions."""
    import json
    import shutil

    edited = tmp_path / "left"
    shutil.copytree(saved_policy_dir, edited)
    file = edited / "vlm" / "tokenizer_config.json"
    file.write_text(json.dumps(json.loads(file.read_text()) | {"padding_side": "left"}))
    original, loaded = SimVLAPolicy.from_pretrained(saved_policy_dir), SimVLAPolicy.from_pretrained(edited)
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    a, b = original.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise)
    assert torch.equal(a, b), f"the left-padded tokenizer file changed the actions by {(a - b).abs().max()}"
    assert loaded.config.tokenizer_padding_side == loaded.instruction_tokens.tokenizer.padding_side == "right"


def test_pretrained_vlm_weights_are_loaded(tiny_smolvlm):
    from transformers import AutoModel

    reference = AutoModel.from_pretrained(tiny_smolvlm).state_dict()
    loaded = SimVLAPolicy(make_config(tiny_smolvlm, load_vlm_weights=True)).model.vlm.model.state_dict()
    random = SimVLAPolicy(make_config(tiny_smolvlm, load_vlm_weights=False)).model.vlm.model.state_dict()
    key = "text_model.layers.0.self_attn.q_proj.weight"
    assert torch.equal(loaded[key], reference[key])
    assert not torch.equal(random[key], reference[key])


def test_optimizer_groups_give_the_vlm_a_tenth_of_the_lr(policy):
    groups = policy.get_optim_params()
    vlm_ids = {id(p) for p in policy.model.vlm.parameters()}
    assert all(id(p) not in vlm_ids for p in groups[0]["params"])
    assert {id(p) for p in groups[1]["params"]} == vlm_ids
    assert groups[1]["lr"] == pytest.approx(2e-4 * 0.1)
    n = sum(p.numel() for g in groups for p in g["params"])
    assert n == sum(p.numel() for p in policy.parameters())


def test_freeze_vlm(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, freeze_vlm=True)).train()
    loss, _ = policy.forward(make_batch())
    loss.backward()
    assert all(p.grad is None for p in policy.model.vlm.parameters())
    assert any(p.grad is not None for p in policy.model.head.parameters())
    assert len(policy.get_optim_params()) == 1


def test_vlm_freeze_steps_trains_only_action_encoder_decoder_first(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm, vlm_freeze_steps=1)).train()
    policy.forward(make_batch())[0].backward()
    trained = {n for n, p in policy.named_parameters() if p.grad is not None}
    io = ("model.head.action_encoder.", "model.head.action_decoder.")
    assert trained == {n for n, _ in policy.named_parameters() if n.startswith(io)}  # both, and only them
    policy.zero_grad(set_to_none=True)  # one training step done: the warm-up is over
    policy.forward(make_batch())[0].backward()
    vlm = [p for n, p in policy.named_parameters() if n.startswith("model.vlm.")]
    assert vlm and all(p.grad is not None for p in vlm)


def test_a_checkpoint_past_its_freeze_window_says_so_when_training_continues(tiny_smolvlm, caplog):
    """Resume and --policy.path fine-tuning load alike, so the count continues: a fine-tune that expects
    the window again is told how to get it (docs/reliability.md, review item 3)."""
    import logging

    policy = SimVLAPolicy(make_config(tiny_smolvlm, vlm_freeze_steps=2)).train()
    policy.training_forward_passes.fill_(2)  # as loaded from a checkpoint trained exactly its window
    with caplog.at_level(logging.WARNING):
        policy.forward(make_batch())
    assert "set --policy.vlm_freeze_steps=4" in caplog.text
    assert all(p.requires_grad for p in policy.model.vlm.parameters())  # outside the window
    for steps in (2, 0):  # a fresh policy inside its window, and no window at all: nothing to say
        caplog.clear()
        fresh = SimVLAPolicy(make_config(tiny_smolvlm, vlm_freeze_steps=steps)).train()
        with caplog.at_level(logging.WARNING):
            fresh.forward(make_batch())
        assert "window is already over" not in caplog.text, steps


def test_the_freeze_schedule_never_unfreezes_what_was_frozen_elsewhere(tiny_smolvlm):
    """freeze_vlm and weights frozen by hand (as PEFT freezes its base model) stay frozen after the window."""
    policy = SimVLAPolicy(make_config(tiny_smolvlm, vlm_freeze_steps=1, freeze_vlm=True)).train()
    frozen_by_hand = policy.model.head.blocks[0].mlp.fc1.weight
    frozen_by_hand.requires_grad_(False)
    for _ in range(3):  # inside the window, then twice after it
        policy.zero_grad(set_to_none=True)
        policy.forward(make_batch())[0].backward()
    assert not frozen_by_hand.requires_grad and frozen_by_hand.grad is None
    assert not any(p.requires_grad for p in policy.model.vlm.parameters())
    assert policy.model.head.blocks[1].mlp.fc1.weight.grad is not None  # the rest of the head trains again


def test_training_without_the_policy_param_groups_warns_about_the_vlm_lr(tiny_smolvlm, caplog):
    """--use_policy_training_preset=false gives the optimizer policy.parameters(): no VLM ×0.1 group."""
    import logging

    policy = SimVLAPolicy(make_config(tiny_smolvlm)).train()
    with caplog.at_level(logging.WARNING):
        policy.forward(make_batch())
        policy.forward(make_batch())
    assert sum("full learning rate" in r.message for r in caplog.records) == 1
    for other, why in [
        (SimVLAPolicy(make_config(tiny_smolvlm)), "the VLM group was built"),
        (SimVLAPolicy(make_config(tiny_smolvlm, freeze_vlm=True)), "the VLM does not train"),
        (SimVLAPolicy(make_config(tiny_smolvlm, vlm_lr_multiplier=1.0)), "the VLM trains at lr anyway"),
    ]:
        caplog.clear()
        if why == "the VLM group was built":
            other.get_optim_params()
        with caplog.at_level(logging.WARNING):
            other.train().forward(make_batch())
        assert not any("full learning rate" in r.message for r in caplog.records), why


@pytest.mark.parametrize("conditioning", ["concat", "cross_attention", "adaln"])
def test_florence2_backbone_trains_one_step(tiny_florence2, conditioning):
    policy = SimVLAPolicy(make_config(tiny_florence2, conditioning=conditioning)).train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    loss, info = policy.forward(make_batch())
    loss.backward()
    opt.step()
    assert torch.isfinite(loss) and loss.item() > 0 and info == {}  # lerobot-train logs the loss itself
    changed = {n for n, p in policy.named_parameters() if not torch.equal(before[n], p)}
    assert any(n.startswith("model.vlm.vision_tower") for n in changed)
    assert any(n.startswith("model.vlm.encoder") for n in changed)
    assert any(n.startswith("model.head.") for n in changed)


@pytest.mark.parametrize("mask_padding", [True, False])
def test_text_padding_is_masked_in_a_bidirectional_vlm(tiny_florence2, mask_padding):
    """Florence-2's encoder is bidirectional, so unmasked pads reach the real tokens; mask_padding (the fix)
    makes the real tokens independent of the pad ids. (SmolVLM's LM is causal and right-padded: there the
    real tokens never see the pads, and the fix that matters is the head's key mask.)"""
    policy = SimVLAPolicy(make_config(tiny_florence2, mask_padding=mask_padding)).eval()
    inputs = policy.prepare_inputs(make_batch())
    _, text_mask = policy.instruction_tokens(make_batch()["task"], 2, "cpu")
    ids2 = inputs.input_ids.clone()
    ids2[~text_mask] = 5  # other pad ids
    images = views_to_pixels(inputs.views, policy.config, *image_stats(policy.config))
    z, _ = policy.model.vlm(images, inputs.image_mask, inputs.input_ids, inputs.text_mask)
    z2, _ = policy.model.vlm(images, inputs.image_mask, ids2, inputs.text_mask)
    n_img = z.shape[1] - text_mask.shape[1]
    real = torch.cat([torch.ones(2, n_img, dtype=torch.bool), text_mask], 1)
    assert torch.allclose(z[real], z2[real], atol=1e-5) == mask_padding


def test_processors_normalize_and_unnormalize(policy):
    from lerobot.processor import NormalizerProcessorStep

    stats = {
        "observation.state": {"mean": torch.full((8,), 2.0), "std": torch.full((8,), 4.0)},
        "action": {"mean": torch.full((7,), 1.0), "std": torch.full((7,), 0.5)},
    }
    pre, post = make_simvla_pre_post_processors(policy.config, stats)
    names = [s.__class__.__name__ for s in pre.steps]
    assert names == [  # the (un)normalizer: LeRobot's, subclassed to check its stats where it loads
        "RenameObservationsProcessorStep",
        "AddBatchDimensionProcessorStep",
        "DeviceProcessorStep",
        "normalizer_processor",
    ]
    assert isinstance(pre.steps[3], NormalizerProcessorStep)
    batch = make_batch()
    out = pre(dict(batch))
    assert torch.allclose(out["observation.state"], (batch["observation.state"] - 2.0) / 4.0, atol=1e-6)
    assert torch.allclose(out["action"], (batch["action"] - 1.0) / 0.5, atol=1e-6)
    assert out["task"] == batch["task"]
    assert torch.allclose(post(torch.zeros(2, 7)), torch.ones(2, 7))


def test_invalid_views_are_masked_out(policy):
    """Valid views form a prefix; an invalid view's pixels cannot reach the other tokens."""
    batch = make_batch()
    inputs = policy.prepare_inputs(batch)
    images, ids, mask = (
        views_to_pixels(inputs.views, policy.config, *image_stats(policy.config)),
        inputs.input_ids,
        inputs.text_mask,
    )
    view_mask = torch.tensor([[True, True], [True, False]])
    z, token_mask = policy.model.vlm(images, view_mask, ids, mask)
    other = images.clone()
    other[1, 1] = torch.randn_like(other[1, 1])
    z2, _ = policy.model.vlm(other, view_mask, ids, mask)
    assert torch.allclose(z[token_mask], z2[token_mask], atol=1e-5)
    # 16 tokens per 64 px view of the tiny VLM
    assert not token_mask[1, 16:32].any() and token_mask[0, 16:32].all()


def test_authors_pixel_path_is_pils_two_step_resize(tiny_smolvlm):
    """authors_resize_via=224: 256 → 224 → image_size with PIL bilinear on uint8 frames, bit for bit; the
    one-step antialiased resize (the default) sees other pixels."""
    import numpy as np
    from PIL import Image

    from lerobot_policy_simvla.vlm import authors_pixel_path

    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (2, 3, 256, 256), generator=g, dtype=torch.uint8)
    ours = authors_pixel_path(frames.float() / 255, 224, 64)
    for frame, out in zip(frames, ours, strict=True):
        pil = Image.fromarray(frame.permute(1, 2, 0).numpy()).resize((224, 224), Image.BILINEAR)
        expected = np.asarray(pil.resize((64, 64), Image.BILINEAR))
        assert torch.equal(out, torch.from_numpy(expected.copy()).permute(2, 0, 1).float() / 255)
    batch = make_batch(size=256) | {"observation.images.image": frames.float() / 255}
    authors, plain = (
        views_to_pixels(p.prepare_inputs(batch).views, p.config, *image_stats(p.config))
        for p in (
            SimVLAPolicy(make_config(tiny_smolvlm, authors_resize_via=224)),
            SimVLAPolicy(make_config(tiny_smolvlm)),
        )
    )
    assert authors.shape == plain.shape == (2, 2, 3, 64, 64)
    assert (authors - plain).abs().max() > 0.05


def test_split_action_uses_the_recorded_layout_or_the_whole_action(tiny_smolvlm):
    plain = SimVLAPolicy(make_config(tiny_smolvlm))
    action = torch.arange(14.0).view(2, 7)
    assert list(plain.split_action(action)) == ["action"] and torch.equal(
        plain.split_action(action)["action"], action
    )
    merged = SimVLAPolicy(make_config(tiny_smolvlm, action_layout=[["action.arm", 6], ["action.gripper", 1]]))
    parts = merged.split_action(action)
    assert torch.equal(parts["action.arm"], action[:, :6]) and torch.equal(
        parts["action.gripper"], action[:, 6:]
    )


def test_the_training_loss_masks_padding_and_reduces_per_sample(policy):
    """As test_forward_reduction_none_and_uses_the_padding_mask, in training mode: each call is seeded by the
    forward count, so fresh copies compare like for like."""
    batch = make_batch()
    batch["action_is_pad"][:, 5:] = True
    fresh = lambda: copy.deepcopy(policy).train()  # noqa: E731
    torch.manual_seed(0)
    loss, _ = fresh().forward(batch)
    torch.manual_seed(0)
    unmasked, _ = fresh().forward(batch | {"action_is_pad": torch.zeros(2, 10, dtype=torch.bool)})
    assert not torch.equal(loss, unmasked)
    all_padded = batch | {"action_is_pad": torch.ones(2, 10, dtype=torch.bool)}
    assert fresh().forward(all_padded)[0].item() == 0.0  # nothing left to regress
    torch.manual_seed(0)
    per_sample, info = fresh().forward(batch, reduction="none")
    assert per_sample.shape == (2,) and info == {} and torch.allclose(per_sample.mean(), loss)


def test_the_model_loss_is_a_mean_by_default(policy):
    inputs = policy.prepare_inputs(make_batch(), targets=True)
    assert policy.model.loss(inputs, inputs.actions, inputs.action_is_pad).shape == ()


def test_training_forward_passes_count_one_per_training_forward(tiny_smolvlm):
    policy = SimVLAPolicy(make_config(tiny_smolvlm)).train()
    for _ in range(3):
        policy.forward(make_batch())
    policy.eval().forward(make_batch())  # validation passes are not counted
    assert int(policy.training_forward_passes) == 3


def test_save_pretrained_writes_the_given_state_dict(policy, tmp_path):
    """LeRobot 0.6.1's lerobot-train saves the accelerator's unwrapped state dict, which may differ from the
    module's; LeRobot main gathers it inside its own save and takes none, so passing one is refused."""
    from safetensors.torch import load_file

    from lerobot_policy_simvla.compat import SAVE_TAKES_STATE_DICT

    state = {k: v.clone() for k, v in policy.state_dict().items()}
    state["model.head.norm.bias"] += 1.0
    if not SAVE_TAKES_STATE_DICT:  # LeRobot main
        with pytest.raises(ValueError, match="takes no state_dict"):
            policy._save_pretrained(tmp_path, state_dict=state)
        return
    policy._save_pretrained(tmp_path, state_dict=state)
    saved = load_file(tmp_path / "model.safetensors")
    assert torch.equal(saved["model.head.norm.bias"], state["model.head.norm.bias"])


def test_from_pretrained_passes_the_hub_options_on(saved_policy_dir, monkeypatch):
    """A hub id goes through huggingface_hub with the caller's revision, cache and download options."""
    calls = []

    def snapshot_download(repo_id, **kwargs):
        calls.append((repo_id, kwargs))
        return str(saved_policy_dir)

    monkeypatch.setattr("lerobot_policy_simvla.checkpoint.snapshot_download", snapshot_download)
    SimVLAPolicy.from_pretrained("user/simvla")
    SimVLAPolicy.from_pretrained(
        "user/simvla", revision="v1", cache_dir="/c", force_download=True, local_files_only=True, token="t"
    )
    defaults = dict(revision=None, cache_dir=None, force_download=False, local_files_only=False, token=None)
    given = dict(revision="v1", cache_dir="/c", force_download=True, local_files_only=True, token="t")
    for (repo, kwargs), expected in zip(calls, [defaults, given], strict=True):
        assert repo == "user/simvla" and {k: kwargs[k] for k in expected} == expected


@pytest.fixture
def saved_policy_dir(policy, tmp_path):
    path = tmp_path / "saved"
    policy.save_pretrained(path)
    return path


def test_gradient_checkpointing_only_when_asked_and_only_in_training(tiny_smolvlm, monkeypatch):
    """Same math either way; checkpointing trades compute for memory, so it must not run when not asked."""
    import lerobot_policy_simvla.action_head as action_head

    calls = []
    real = action_head.checkpoint
    monkeypatch.setattr(action_head, "checkpoint", lambda *a, **k: calls.append(1) or real(*a, **k))
    for flag, train, expect in [(False, True, False), (True, False, False), (True, True, True)]:
        calls.clear()
        policy = SimVLAPolicy(make_config(tiny_smolvlm, gradient_checkpointing=flag)).train(train)
        policy.forward(make_batch())
        assert bool(calls) == expect, (flag, train)


def test_the_vlm_keeps_activations_only_when_some_vlm_weight_trains(tiny_smolvlm):
    for freeze, train, expect in [(False, True, True), (True, True, False), (False, False, False)]:
        policy = SimVLAPolicy(make_config(tiny_smolvlm, freeze_vlm=freeze)).train(train)
        grad_modes = []

        def recording(*a, original=policy.model.vlm.forward, modes=grad_modes):
            modes.append(torch.is_grad_enabled())
            return original(*a)

        policy.model.vlm.forward = recording
        if train:
            policy.forward(make_batch())
        else:
            policy.predict_action_chunk(make_batch())
        assert grad_modes == [expect], (freeze, train)


def test_the_heads_context_mask_hides_the_text_padding(policy):
    """The fix that matters for SmolVLM (a causal LM padded on the right): the head never attends pads."""
    inputs = policy.prepare_inputs(make_batch())
    ctx = policy.model.observe(inputs)
    text = inputs.text_mask
    assert ctx.token_mask is not None and ctx.token_mask.shape == ctx.tokens.shape[:2]  # (B, L) context
    assert ctx.token_mask[:, : -text.shape[1]].all()  # the views
    assert torch.equal(ctx.token_mask[:, -text.shape[1] :], text)  # real text tokens only
    assert not text.all()  # the instructions are shorter than tokenizer_max_length: pads exist


def test_a_merged_datasets_action_layout_is_recorded_from_its_features(tiny_smolvlm, tmp_path):
    """lerobot-train passes dataset_meta: a merged dataset's layout (its feature names) goes into the
    config, which split_action then uses; a layout already set wins."""
    from types import SimpleNamespace

    from lerobot_policy_simvla.action_layout import entry_names

    layout = [["action.left_arm", 3], ["action.gripper", 4]]
    merged = SimpleNamespace(features={"action": {"names": entry_names(layout)}}, root=tmp_path / "merged")
    policy = SimVLAPolicy(make_config(tiny_smolvlm), dataset_meta=merged)
    assert policy.config.action_layout == layout
    assert set(policy.split_action(torch.zeros(2, 7))) == {"action.left_arm", "action.gripper"}
    given = SimVLAPolicy(make_config(tiny_smolvlm, action_layout=[["action", 7]]), dataset_meta=merged)
    assert given.config.action_layout == [["action", 7]]
    plain = SimpleNamespace(features={"action": {"names": [f"j{i}" for i in range(7)]}}, root=tmp_path / "p")
    assert SimVLAPolicy(make_config(tiny_smolvlm), dataset_meta=plain).config.action_layout is None


def test_the_head_is_built_from_every_head_field_of_the_config(tiny_smolvlm):
    """head_from_config passes each field on (none may fall back to a default of ActionHead's own)."""
    from lerobot_policy_simvla.modeling_simvla import head_from_config

    config = make_config(
        tiny_smolvlm, head_mlp_ratio=2.0, head_time_dim=16, head_dropout=0.2, head_max_len=300, chunk_size=6
    )
    head = head_from_config(config, context_dim=24)
    block = head.blocks[0]
    assert block.mlp.fc1.out_features == 2 * config.head_hidden_size
    assert head.time_dim == 16 and head.action_encoder.in_features == 7 + 8 + 16
    assert block.mlp.drop.p == 0.2 and block.attn.dropout == 0.2
    assert head.pos_emb.shape[1] == 300 and head.chunk_size == 6 and head.context_proj.in_features == 24


def test_the_forward_pass_count_is_an_exact_integer(policy):
    """It seeds each step and drives the freeze window; a float count would stop counting at 2^24 steps."""
    assert policy.training_forward_passes.dtype == torch.int64


def test_text_padding_does_not_change_the_predicted_actions(tiny_smolvlm):
    """More pad tokens after the instruction leave the actions as they were: the VLM's text mask reaches the
    head's keys on the inference path too (the pads come last, so no real token changes position)."""
    torch.manual_seed(0)
    short = SimVLAPolicy(make_config(tiny_smolvlm, tokenizer_max_length=24)).eval()
    long = SimVLAPolicy(make_config(tiny_smolvlm, tokenizer_max_length=40)).eval()
    long.load_state_dict(short.state_dict())
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    a, b = short.predict_action_chunk(batch, noise=noise), long.predict_action_chunk(batch, noise=noise)
    assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()


# --- end-to-end values: the call sites of the flow-matching math -----------------------------------------
def test_loss_equals_a_hand_computation_at_a_fixed_noise_and_time(tiny_smolvlm, monkeypatch):
    """`SimVLA.loss` from the batch to the number, at a fixed ε and t: x_t = t·ε + (1 − t)·x, target ε − x,
    MSE over the steps that are not padding. Pins the call site (which tensor is the noise, which the
    actions), which the unit tests of flow_matching.py cannot."""
    from lerobot_policy_simvla import flow_matching

    policy = SimVLAPolicy(make_config(tiny_smolvlm, dtype="float32")).eval()  # dropout off
    batch = make_batch()
    batch["action_is_pad"][:, -3:] = True
    inputs = policy.prepare_inputs(batch, targets=True)
    x, is_pad = inputs.actions, inputs.action_is_pad
    eps = torch.randn(x.shape, generator=torch.Generator().manual_seed(1))
    t = torch.tensor([0.3, 0.8])
    monkeypatch.setattr(torch, "randn_like", lambda like, **kw: eps.clone())
    monkeypatch.setattr(flow_matching, "sample_time", lambda *a, **kw: t.clone())
    with torch.no_grad():
        loss = policy.model.loss(inputs, x, is_pad)
        ctx = policy.model.observe(inputs)
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * x
        err = (policy.model.head.velocity(ctx, x_t, t) - (eps - x)) ** 2
    expected = err[~batch["action_is_pad"]].mean()
    assert torch.allclose(loss, expected, rtol=1e-5, atol=1e-7), (loss, expected)
    swapped = t[:, None, None] * x + (1 - t[:, None, None]) * eps  # the mutation this test exists for
    with torch.no_grad():
        wrong = ((policy.model.head.velocity(ctx, swapped, t) - (eps - x)) ** 2)[
            ~batch["action_is_pad"]
        ].mean()
    assert not torch.allclose(wrong, expected, rtol=1e-3)


def test_a_predicted_chunk_equals_a_hand_euler_integration(tiny_smolvlm):
    """`predict_action_chunk` at a fixed noise: Euler from t = 1 to 0 in num_inference_steps equal steps,
    x ← x − (1/N)·v_θ(x, o, t), with the VLM run once (§3.3)."""
    steps = 4
    policy = SimVLAPolicy(make_config(tiny_smolvlm, dtype="float32", num_inference_steps=steps)).eval()
    batch = make_batch()
    noise = torch.randn(2, 10, 7, generator=torch.Generator().manual_seed(2))
    actions = policy.predict_action_chunk(batch, noise=noise)
    with torch.no_grad():
        ctx = policy.model.observe(policy.prepare_inputs(batch))
        x = noise.clone()
        for k in range(steps):
            x = x - policy.model.head.velocity(ctx, x, torch.full((2,), 1 - k / steps)) / steps
    assert torch.allclose(actions, x, atol=1e-5), (actions - x).abs().max()
