"""The paper contract: every default of the recipe, with its source, asserted where it is used.

Each row of DEFAULTS is checked twice: as the config's default, and (below) in the object the default
builds: the optimizer's groups and betas, the head built from the preset, the time sampler's arguments,
the number of Euler steps taken, the processors' modes. Changing a default without changing this table
fails here, and so does a default that is read wrongly where it is used.
"""

import dataclasses
import re

import pytest
import torch
from conftest import make_batch, make_config
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature

from lerobot_policy_simvla import SimVLAConfig, SimVLAPolicy, make_simvla_pre_post_processors
from lerobot_policy_simvla.action_head import Block
from lerobot_policy_simvla.modeling_simvla import head_from_config
from lerobot_policy_simvla.vlm import image_stats, views_to_pixels

# field: its paper default. Where each comes from is declared once, in the field (config_fields.knob),
# and read from there: a paper knob without a pin here, or a pin of a field that is no paper knob, fails.
DEFAULTS = {
    "chunk_size": 10,
    "n_action_steps": 5,
    "vlm_model_name": "HuggingFaceTB/SmolVLM-500M-Instruct",
    "freeze_vlm": False,
    "image_size": 384,
    "image_mean": (0.485, 0.456, 0.406),
    "image_std": (0.229, 0.224, 0.225),
    "resize_interpolation": "bilinear",
    "authors_resize_via": None,
    "tokenizer_max_length": 50,
    "tokenizer_padding_side": "right",
    "mask_padding": True,
    "head_size": "large",
    "head_mlp_ratio": 4.0,
    "head_dropout": 0.1,
    "head_time_dim": 32,
    "head_max_len": 512,
    "conditioning": "concat",
    "num_inference_steps": 10,
    "time_beta_alpha": 1.5,
    "time_min": 0.001,
    "action_target_offset": 0,
    "normalization_eps": 1e-8,
    "normalization_mapping": {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD,
    },
    "optimizer_lr": 2e-4,
    "vlm_lr_multiplier": 0.1,
    "optimizer_betas": (0.9, 0.95),
    "optimizer_eps": 1e-8,
    "optimizer_weight_decay": 0.0,
    "optimizer_grad_clip_norm": 1.0,
    "scheduler": "none",
    "scheduler_warmup_steps": 0,
    "scheduler_decay_steps": 150_000,
    "scheduler_decay_lr": 0.0,
    "vlm_freeze_steps": 0,
    "dtype": "auto",
}
# off by default, the fast paths and the other settings: the plain path is the one of the paper's numbers
OFF_BY_DEFAULT = [
    "prefix_cache",
    "inference_bf16",
    "compile_model",
    "cuda_graph",
    "gradient_checkpointing",
    "optimizer_fused",
    "rtc_config",
    "empty_cameras",
    "head_hidden_size",
    "head_depth",
    "head_num_heads",
]
NORMALIZATION = DEFAULTS["normalization_mapping"]  # Table 6: action/state normalization on (per dimension)


def test_every_default_is_the_papers():
    config = SimVLAConfig()
    sources = {f.name: f.metadata["source"] for f in dataclasses.fields(config) if "source" in f.metadata}
    assert sources.keys() == DEFAULTS.keys(), "a paper knob without its pin, or a pin of no paper knob"
    for field, default in DEFAULTS.items():
        assert getattr(config, field) == default, (
            f"{field}: {getattr(config, field)!r} != {default!r} ({sources[field]})"
        )
    assert not any(getattr(config, field) for field in OFF_BY_DEFAULT)
    assert config.n_obs_steps == 1  # §3.1: one observation o_t


def test_the_preset_builds_the_large_head_of_table_6():
    config = SimVLAConfig(  # LIBERO's 8-d state and 7-d action
        input_features={
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    with torch.device("meta"):
        head = head_from_config(config, context_dim=960)  # SmolVLM-500M's width
    assert sum(p.numel() for p in head.parameters()) == 303_876_103
    assert len(head.blocks) == 24 and head.blocks[0].attn.num_heads == 16
    assert head.blocks[0].mlp.fc1.out_features == 4 * 1024 and head.pos_emb.shape == (1, 512, 1024)
    assert head.action_encoder.in_features == 7 + 8 + 32  # [x_t | proprio | 32-d time embedding]
    assert SimVLAConfig(head_size="small").head_dims == (768, 12, 12)
    assert SimVLAConfig(head_size="small", head_depth=2).head_dims == (768, 2, 12)  # an override wins


def policy_with_defaults(vlm_dir):
    """The class defaults, except what the tiny test VLM cannot take (conftest.make_config: its 64 px views,
    a tiny head on the same code path, the features)."""
    return SimVLAPolicy(make_config(vlm_dir))


def test_the_optimizer_and_schedule_built_from_the_defaults(tiny_smolvlm):
    policy = policy_with_defaults(tiny_smolvlm)
    preset = policy.config.get_optimizer_preset()
    assert (preset.lr, preset.betas, preset.eps, preset.weight_decay, preset.grad_clip_norm) == (
        2e-4,
        (0.9, 0.95),
        1e-8,
        0.0,
        1.0,
    )
    assert policy.config.get_scheduler_preset() is None  # no warm-up, no scheduler
    assert type(preset).__name__ == "AdamWConfig" and "fused" not in vars(preset)  # not the fused kernel
    assert SimVLAConfig(optimizer_eps=1e-6).get_optimizer_preset().eps == 1e-6  # passed, not defaulted
    warmup = SimVLAConfig(scheduler_warmup_steps=1).get_scheduler_preset()  # Table 8: constant after warm-up
    assert type(warmup).__name__ == "ConstantWithWarmupSchedulerConfig" and warmup.num_warmup_steps == 1
    cosine = SimVLAConfig(scheduler="cosine").get_scheduler_preset()  # the Table 6 ablation
    assert (cosine.num_warmup_steps, cosine.num_decay_steps, cosine.peak_lr, cosine.decay_lr) == (
        0,
        150_000,
        2e-4,
        0.0,
    )
    optimizer = preset.build(policy.get_optim_params())
    head_group, vlm_group = optimizer.param_groups
    assert type(optimizer).__name__ == "AdamW" and head_group["betas"] == (0.9, 0.95)
    assert head_group["lr"] == 2e-4 and vlm_group["lr"] == 2e-4 * 0.1 and head_group["weight_decay"] == 0.0
    vlm = {id(p) for p in policy.model.vlm.parameters()}
    assert {id(p) for p in vlm_group["params"]} == vlm  # the whole VLM is fine-tuned at × 0.1


def test_the_time_sampler_and_targets_used_by_the_loss(tiny_smolvlm, monkeypatch):
    from lerobot_policy_simvla import flow_matching as fm

    policy = policy_with_defaults(tiny_smolvlm).train()
    calls = []
    original = fm.sample_time
    monkeypatch.setattr(fm, "sample_time", lambda *a, **k: calls.append(k) or original(*a, **k))
    policy.forward(make_batch())
    assert calls and calls[0]["alpha"] == 1.5 and calls[0]["t_min"] == 0.001
    assert policy.config.action_delta_indices == list(range(10))  # targets a[t … t+9]


def test_euler_steps_receding_horizon_and_inputs_built_from_the_defaults(tiny_smolvlm):
    policy = policy_with_defaults(tiny_smolvlm).eval()
    calls = []
    policy.model.head.action_encoder.register_forward_hook(lambda *a: calls.append(1))
    obs = {k: v for k, v in make_batch().items() if not k.startswith("action")}
    policy.reset()
    for _ in range(5):
        policy.select_action(obs)
    assert len(calls) == 10  # one chunk: 10 Euler steps, then 5 actions from the queue
    policy.select_action(obs)
    assert len(calls) == 20  # the 6th action re-plans
    inputs = policy.prepare_inputs(obs)
    assert inputs.input_ids.shape == (2, 50) and inputs.text_mask is not None  # 50 tokens, pads masked
    assert all(
        isinstance(b, Block) and not hasattr(b, "cross_attn") for b in policy.model.head.blocks
    )  # concat
    assert not policy.model.head.prefix_cache
    dropouts = {m.p for m in policy.model.head.modules() if isinstance(m, torch.nn.Dropout)}
    assert dropouts == {0.1} and policy.model.head.blocks[0].attn.dropout == 0.1
    assert all(p.requires_grad for p in policy.model.vlm.parameters())  # not frozen
    assert policy.sample_actions == policy.model.sample_actions  # not compiled
    assert policy.model.step_velocity == policy.model.head.velocity  # no CUDA graph
    assert not policy.model.head.gradient_checkpointing
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=False):
        policy.reset()
        seen = []
        hook = policy.model.head.action_decoder.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
        policy.predict_action_chunk(obs)
        hook.remove()
    assert set(seen) == {torch.float32}  # no bf16 autocast at inference


def test_images_are_resized_to_384_bilinear_and_imagenet_normalised(tiny_smolvlm):

    features = {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    config = SimVLAConfig(
        input_features=features, output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))}
    )
    image = torch.rand(1, 3, 256, 256, generator=torch.Generator().manual_seed(0))
    images = views_to_pixels((image,), config, *image_stats(config))
    resized = torch.nn.functional.interpolate(image, size=(384, 384), mode="bilinear", antialias=True)
    mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
    std = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)
    assert images.shape == (1, 1, 3, 384, 384)
    assert torch.allclose(images[:, 0], (resized - mean) / std, atol=1e-6)


def test_processors_built_from_the_defaults(tiny_smolvlm):
    policy = policy_with_defaults(tiny_smolvlm)
    stats = {
        "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
        "action": {"mean": torch.zeros(7), "std": torch.ones(7)},
    }
    pre, post = make_simvla_pre_post_processors(policy.config, stats)
    normalizer, unnormalizer = pre.steps[-1], post.steps[0]
    assert normalizer.norm_map == NORMALIZATION and unnormalizer.norm_map == NORMALIZATION
    assert normalizer.eps == unnormalizer.eps == 1e-8


def own_fields() -> list[dataclasses.Field]:
    """SimVLAConfig's fields, not LeRobot's base config's nor the old names kept for old checkpoints."""
    from lerobot.configs import PreTrainedConfig

    from lerobot_policy_simvla.compat import OldFieldNames

    inherited = {f.name for cls in (PreTrainedConfig, OldFieldNames) for f in dataclasses.fields(cls)}
    return [f for f in dataclasses.fields(SimVLAConfig) if f.name not in inherited]


def test_every_field_declares_what_it_accepts_and_why_it_is_there():
    """One place per field (config_fields.knob / setting): what it accepts, and its paper source or
    the reason for a field that is no paper knob. check_config refuses a value of the wrong kind for each."""
    for f in own_fields():
        assert "accepts" in f.metadata, f"{f.name} declares no bound or choice"
        assert ("source" in f.metadata) != ("why" in f.metadata), f"{f.name}: a paper source or a reason"
        with pytest.raises(
            ValueError,
            match=rf"^{f.name}=.* is invalid: expected {re.escape(f.metadata['accepts'].expected)}",
        ):
            SimVLAConfig(**{f.name: object()})
