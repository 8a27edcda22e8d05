"""SimVLA 2.0 (`--policy.type=simvla2`): the encoder, the tokenizer, the sequence, the optimizer groups, and
the policy through the real lerobot-train, from_pretrained and a hub round trip. Offline: a tiny full SigLIP
of the real classes and a local WordPiece tokenizer (tools/offline_vlm.py)."""

import json

import pytest
import torch
from conftest import make_batch, make_simvla2_config
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from safetensors.torch import load_file
from test_hub import fine_tune_from_hub, offline_hub
from transformers import AutoTokenizer, SiglipModel

from lerobot_policy_simvla import SimVLA2Config, SimVLA2Policy, SimVLAPolicy
from lerobot_policy_simvla.checkpoint import load_config
from lerobot_policy_simvla.vlm import SigLIPBackbone


@pytest.fixture
def policy(tiny_siglip, tiny_wordpiece):
    torch.manual_seed(0)
    return SimVLA2Policy(make_simvla2_config(tiny_siglip, tiny_wordpiece, vlm_freeze_steps=0))


def test_the_type_is_registered_with_its_class_and_processors(tiny_siglip, tiny_wordpiece):
    """What LeRobot looks up by name: the config class, the policy class beside it, its processor factory."""
    assert PreTrainedConfig.get_choice_class("simvla2") is SimVLA2Config
    assert get_policy_class("simvla2") is SimVLA2Policy
    config = make_simvla2_config(tiny_siglip, tiny_wordpiece)
    stats = {
        k: {"mean": torch.zeros(d), "std": torch.ones(d)}
        for k, d in [("observation.state", 8), ("action", 7)]
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    assert pre.steps[-1].eps == 1e-6  # their z-score: std + 1e-6


def test_the_tokenizer_is_uncased_wordpiece_padded_to_50(tiny_wordpiece, policy):
    tok = AutoTokenizer.from_pretrained(tiny_wordpiece)
    ids, mask = policy.instruction_tokens.encode("Pick up the BLACK bowl")
    assert len(ids) == 50 and sum(mask) == 7  # [CLS] pick up the black bowl [SEP], then pads
    assert tok.convert_ids_to_tokens(ids[:7]) == ["[CLS]", "pick", "up", "the", "black", "bowl", "[SEP]"]
    assert set(ids[7:]) == {tok.pad_token_id}


def test_a_full_siglip_loads_as_its_vision_tower_alone(tiny_siglip, tiny_wordpiece):
    """Pretrained weights from a full SigLIP (text and vision): the vision tower's weights, no pooling head,
    no text tower; the instruction embedding is PyTorch's N(0, 1) at the tower's width."""
    torch.manual_seed(0)
    policy = SimVLA2Policy(make_simvla2_config(tiny_siglip, tiny_wordpiece, load_vlm_weights=True))
    vlm = policy.model.vlm
    assert isinstance(vlm, SigLIPBackbone) and not hasattr(vlm.vision_model.vision_model, "head")
    full = SiglipModel.from_pretrained(tiny_siglip).vision_model.state_dict()
    ours = vlm.vision_model.vision_model.state_dict()
    assert set(ours) == {k for k in full if not k.startswith("head.")}
    assert all(torch.equal(ours[k], full[k]) for k in ours)
    names = [n for n, _ in policy.named_parameters()]
    assert not any("text_model" in n or ".head." in n.removeprefix("model.head.") for n in names)
    emb = vlm.text_embedding.weight
    assert emb.shape == (len(policy.instruction_tokens.tokenizer), 32)
    assert abs(emb.std().item() - 1.0) < 0.05 and abs(emb.mean().item()) < 0.05  # N(0, 1), not 0.02


def test_only_real_views_then_the_text_enter_the_sequence(tiny_siglip, tiny_wordpiece, monkeypatch):
    """[view tokens (16 per 64 px view) | 50 text tokens]; no mask unless the text mask is on. An empty camera
    slot adds no token (their rule), where SimVLA would give it masked zero tokens."""
    seen = {}
    for mask_padding, empty in [(False, 0), (True, 0), (False, 1)]:
        config = make_simvla2_config(
            tiny_siglip, tiny_wordpiece, mask_padding=mask_padding, empty_cameras=empty
        )
        policy = SimVLA2Policy(config).eval()
        real = policy.model.head.observe
        monkeypatch.setattr(
            policy.model.head, "observe", lambda z, m, s, real=real: seen.update(z=z, m=m) or real(z, m, s)
        )
        policy.predict_action_chunk(make_batch())
        assert seen["z"].shape == (2, 2 * 16 + 50, 32)
        if mask_padding:
            assert seen["m"][:, :32].all() and seen["m"][:, 32:].sum(1).tolist() == [7, 7]
        else:
            assert seen["m"] is None


def test_other_image_sizes_interpolate_the_positions(tiny_siglip, tiny_wordpiece):
    policy = SimVLA2Policy(make_simvla2_config(tiny_siglip, tiny_wordpiece, image_size=96)).eval()
    assert policy.predict_action_chunk(make_batch()).shape == (2, 10, 7)  # 36 tokens a view


def test_trains_predicts_and_round_trips(policy, tmp_path):
    batch = make_batch()
    loss, _ = policy.train().forward(batch)
    loss.backward()
    assert loss.isfinite() and policy.model.vlm.text_embedding.weight.grad is not None
    policy.eval()
    noise = torch.randn(2, 10, 7)
    chunk = policy.predict_action_chunk(batch, noise=noise)
    policy.save_pretrained(tmp_path)
    vlm_config = json.loads((tmp_path / "vlm" / "config.json").read_text())
    assert vlm_config["model_type"] == "siglip_vision_model" and vlm_config["vision_use_head"] is False
    loaded = SimVLA2Policy.from_pretrained(tmp_path)
    assert torch.equal(loaded.predict_action_chunk(batch, noise=noise), chunk)
    with pytest.raises(ValueError, match="of type 'simvla2', not 'simvla'"):
        SimVLAPolicy.from_pretrained(tmp_path)


def test_four_lr_groups_as_theirs(tiny_siglip, tiny_wordpiece):
    """Vision × vlm_lr_multiplier, text embedding × text_lr_multiplier, the head's core and its action
    encoder/decoder at lr (train_bridge.sh: 0.05 and 0.05)."""
    config = make_simvla2_config(tiny_siglip, tiny_wordpiece, vlm_lr_multiplier=0.05, text_lr_multiplier=0.2)
    policy = SimVLA2Policy(config)
    rest, text, vision = policy.get_optim_params()
    lr = config.optimizer_lr
    assert text["lr"] == pytest.approx(0.2 * lr) and vision["lr"] == pytest.approx(0.05 * lr)
    assert text["params"] == [policy.model.vlm.text_embedding.weight]
    assert len(vision["params"]) == len(list(policy.model.vlm.vision_model.parameters()))
    assert len(rest["params"]) == len(list(policy.model.head.parameters())) and "lr" not in rest


def test_language_dropout_empties_instructions_in_training_only(tiny_siglip, tiny_wordpiece, monkeypatch):
    """Bridge's language dropout: in a training pass about p of the samples get the empty instruction
    ([CLS] [SEP] and pads, their null conditioning), the same ones when the pass is replayed (the schedule's
    per-pass seed); an eval pass and p = 0 drop none."""

    def dropped(language_dropout, passes=1, train=True):
        config = make_simvla2_config(
            tiny_siglip, tiny_wordpiece, language_dropout=language_dropout, train_seed=3
        )
        policy, seen = SimVLA2Policy(config).train(train), []
        real = policy.model.loss
        monkeypatch.setattr(policy.model, "loss", lambda inputs, *a: seen.append(inputs) or real(inputs, *a))
        for _ in range(passes):
            policy.forward(make_batch(batch_size=16))
        empty = torch.tensor(policy.instruction_tokens.encode("")[0])
        assert policy.instruction_tokens.tokenizer.decode(empty, skip_special_tokens=True) == ""
        return [(inputs.input_ids == empty).all(1).tolist() for inputs in seen]

    first, second = dropped(0.5, passes=2)
    assert 0 < sum(first) < 16 and first != second  # each pass draws anew
    assert dropped(0.5) == [first]  # the same samples when the pass is replayed
    assert not any(dropped(0.5, train=False)[0]) and not any(dropped(0.0)[0])


def test_more_cameras_than_view_slots_is_refused(tiny_siglip, tiny_wordpiece):
    img = PolicyFeature(FeatureType.VISUAL, (3, 32, 32))
    features = {f"observation.images.c{i}": img for i in range(4)}
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (8,))
    with pytest.raises(ValueError, match="do not fit num_views=3 view slots"):
        SimVLA2Policy(make_simvla2_config(tiny_siglip, tiny_wordpiece, input_features=features))


# --- the real lerobot-train, from_pretrained, the hub -------------------------------------------------------
def test_lerobot_train_saves_a_simvla2_checkpoint_offline(trained_simvla2_checkpoint):
    ckpt = trained_simvla2_checkpoint
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "simvla2" and config["mask_padding"] is False and config["image_size"] == 64
    assert "model.vlm.text_embedding.weight" in load_file(ckpt / "model.safetensors")
    policy = SimVLA2Policy.from_pretrained(ckpt)
    assert int(policy.training_forward_passes) == 2 and type(load_config(ckpt)) is SimVLA2Config
    train = json.loads((ckpt / "train_config.json").read_text())
    assert train["optimizer"]["lr"] == 5e-4 and train["scheduler"]["num_warmup_steps"] == 2000


def test_hub_round_trip_and_fine_tune(trained_simvla2_checkpoint, tiny_dataset, tmp_path):
    """The checkpoint served from an offline hub cache: loads without its SigLIP or tokenizer source, and
    `lerobot-train --policy.path=<hub id>` fine-tunes it."""
    repo = "someone/simvla2-tiny"
    cache = offline_hub(trained_simvla2_checkpoint, tmp_path / "hub", repo)
    config = json.loads((next(cache.rglob("config.json"))).read_text())
    snapshot = next(p.parent for p in cache.rglob("model.safetensors"))
    (snapshot / "config.json").write_text(json.dumps(config | {"tokenizer_name": "bert-base-uncased"}))
    local, hub = (
        SimVLA2Policy.from_pretrained(trained_simvla2_checkpoint),
        SimVLA2Policy.from_pretrained(repo, cache_dir=cache),
    )
    batch, noise = make_batch(), torch.randn(2, 10, 7)
    assert torch.equal(
        local.predict_action_chunk(batch, noise=noise), hub.predict_action_chunk(batch, noise=noise)
    )
    env = {"HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    tuned = SimVLA2Policy.from_pretrained(fine_tune_from_hub(repo, tiny_dataset, tmp_path / "ft", env))
    assert int(tuned.training_forward_passes) == 4


# --- the recipes: configs/simvla2_<domain>.json against their training/train_<domain>.sh -------------------
RECIPES = {  # preset: (lr, vision ×, text ×, chunk, max_len, warm-up, scheduler, batch, steps, seed)
    "simvla2_libero": (5e-4, 0.1, 1.0, 10, 1024, 2000, "none", 64, 200_000, 1),
    "simvla2_widowx": (1e-4, 0.05, 0.05, 30, 512, 0, "none", 64, 100_000, 0),
    "simvla2_google_robot": (1e-4, 0.05, 1.0, 30, 512, 2000, "cosine", 64, 200_000, 0),
    "simvla2_calvin": (1e-4, 0.1, 1.0, 30, 1024, 2000, "cosine", 32, 200_000, 0),
}


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_presets_are_their_scripts(name, tmp_path):
    """Each preset parses as `lerobot-train --config_path=$(simvla-preset <name>)` does, and builds their
    optimizer (AdamW (0.9, 0.95), no weight decay, clip 1.0) and schedule (LeRobot's own schedulers)."""
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_policy_simvla.tools.presets import preset_path

    args = [f"--output_dir={tmp_path / 'o'}"] + (["--dataset.repo_id=you/calvin"] if "calvin" in name else [])
    cfg = TrainPipelineConfig.from_pretrained(preset_path(name), cli_args=args)
    cfg.validate()
    p = cfg.policy
    lr, vision, text, chunk, max_len, warmup, scheduler, batch, steps, seed = RECIPES[name]
    assert type(p) is SimVLA2Config and p.head_dims == (1024, 24, 16) and p.vlm_freeze_steps == 1000
    assert (p.optimizer_lr, p.vlm_lr_multiplier, p.text_lr_multiplier) == (lr, vision, text)
    assert (p.chunk_size, p.head_max_len, p.scheduler_warmup_steps, p.scheduler) == (
        chunk,
        max_len,
        warmup,
        scheduler,
    )
    assert (cfg.batch_size, cfg.steps, cfg.seed) == (batch, steps, seed)
    assert tuple(cfg.optimizer.betas) == (0.9, 0.95) and cfg.optimizer.weight_decay == 0.0
    assert cfg.optimizer.grad_clip_norm == 1.0
    assert p.language_dropout == (0.1 if name == "simvla2_widowx" else 0.0)  # train_bridge.sh alone
    if scheduler == "cosine":
        assert cfg.scheduler.decay_lr == pytest.approx(0.1 * lr)  # their cosine ends at 0.1 × the base LR
    elif warmup:
        assert cfg.scheduler.num_warmup_steps == warmup
    else:
        assert cfg.scheduler is None  # Bridge: no warm-up, constant
