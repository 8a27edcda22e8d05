"""Converter for the authors' checkpoints, on a synthetic checkpoint laid out exactly like
YuankaiLuo/SimVLA-LIBERO: two views with their norm_stats JSON, or one view with a LeRobot dataset's stats.

The reference forward below is written from the authors' documented equations (docs/paper_to_code.md),
with plain tensor ops and the Hugging Face VLM called directly: it shares no code with the policy.
"""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file
from transformers import AutoModelForImageTextToText, AutoTokenizer

from lerobot_policy_simvla import SimVLAPolicy
from lerobot_policy_simvla.checkpoint import load_config
from lerobot_policy_simvla.tools.convert import convert, main

H, DEPTH, HEADS, CHUNK, SIZE = 32, 2, 4, 10, 64
MEAN_S, STD_S = torch.linspace(-1, 1, 8), torch.linspace(0.1, 0.8, 8)
MEAN_A, STD_A = torch.linspace(-0.5, 0.5, 7), torch.linspace(0.2, 1.0, 7)


def authors_transformer(rnd, context_width: int, state_dim: int) -> dict[str, torch.Tensor]:
    """Random weights of the authors' action transformer (SimVLA's and SimVLA 2.0's alike), by their names:
    H wide, DEPTH blocks, a 7-d action, drawn with `rnd(*shape, s=...)`."""
    sd = {
        "transformer.pos_emb": rnd(1, 512, H, s=0.02),
        "transformer.action_encoder.weight": rnd(H, 7 + state_dim + 32),
        "transformer.action_encoder.bias": rnd(H),
        "transformer.vlm_proj.weight": rnd(H, context_width),
        "transformer.vlm_proj.bias": rnd(H),
        "transformer.norm.weight": 1 + rnd(H),
        "transformer.norm.bias": rnd(H),
        "transformer.action_decoder.weight": rnd(7, H),
        "transformer.action_decoder.bias": rnd(7),
    }
    for i in range(DEPTH):
        p = f"transformer.blocks.{i}."
        sd |= {
            p + "norm1.weight": 1 + rnd(H),
            p + "norm1.bias": rnd(H),
            p + "norm2.weight": 1 + rnd(H),
            p + "norm2.bias": rnd(H),
            p + "attn.qkv.weight": rnd(3 * H, H),
            p + "attn.qkv.bias": rnd(3 * H),
            p + "attn.proj.weight": rnd(H, H),
            p + "attn.proj.bias": rnd(H),
            p + "mlp.fc1.weight": rnd(4 * H, H),
            p + "mlp.fc1.bias": rnd(4 * H),
            p + "mlp.fc2.weight": rnd(H, 4 * H),
            p + "mlp.fc2.bias": rnd(H),
        }
    return sd


def authors_velocity(sd, action_inputs, z, valid=None):
    """The authors' action transformer forward on `authors_transformer`'s weights (SimVLA's and SimVLA 2.0's
    alike): [action tokens | projected z] with learned positions, DEPTH pre-LN blocks (`valid`: the optional
    key mask), the velocity of the action tokens. `action_inputs`: (B, chunk, action + state + time)."""

    def lin(x, name):
        return x @ sd[name + ".weight"].T + sd[name + ".bias"]

    def ln(x, name):
        return F.layer_norm(x, (H,), sd[name + ".weight"], sd[name + ".bias"], eps=1e-5)

    b, chunk = action_inputs.shape[:2]
    seq = torch.cat([lin(action_inputs, "transformer.action_encoder"), lin(z, "transformer.vlm_proj")], 1)
    seq = seq + sd["transformer.pos_emb"][:, : seq.shape[1]]
    n, hd = seq.shape[1], H // HEADS
    for i in range(DEPTH):
        p = f"transformer.blocks.{i}."
        qkv = lin(ln(seq, p + "norm1"), p + "attn.qkv").view(b, n, 3, HEADS, hd).permute(2, 0, 3, 1, 4)
        scores = qkv[0] @ qkv[1].transpose(-1, -2) / math.sqrt(hd)
        if valid is not None:
            scores = scores.masked_fill(~valid, float("-inf"))
        att = torch.softmax(scores, -1) @ qkv[2]
        seq = seq + lin(att.transpose(1, 2).reshape(b, n, H), p + "attn.proj")
        seq = seq + lin(F.gelu(lin(ln(seq, p + "norm2"), p + "mlp.fc1"), approximate="tanh"), p + "mlp.fc2")
    return lin(ln(seq[:, :chunk], "transformer.norm"), "transformer.action_decoder")


def upstream_checkpoint(root, vlm_dir, **config_overrides):
    root.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)

    def rnd(*shape, s=0.2):
        return torch.randn(*shape, generator=g) * s

    vlm = AutoModelForImageTextToText.from_pretrained(vlm_dir)
    sd = {f"vlm.{k}": v.clone() for k, v in vlm.state_dict().items()}
    width = vlm.config.text_config.hidden_size
    sd |= authors_transformer(rnd, context_width=width, state_dim=8)
    save_file({k: v.contiguous() for k, v in sd.items()}, str(root / "model.safetensors"))
    config = {
        "model_type": "smolvlm_vla",
        "hidden_size": H,
        "depth": DEPTH,
        "num_heads": HEADS,
        "mlp_ratio": 4.0,
        "dim_time": 32,
        "max_len_seq": 512,
        "num_actions": CHUNK,
        "action_mode": "libero_joint",
        "use_adaln": False,
        "image_size": SIZE,
        "num_views": 3,
    } | config_overrides
    (root / "config.json").write_text(json.dumps(config))
    stats = {
        "norm_stats": {
            "state": {
                "mean": MEAN_S.tolist(),
                "std": STD_S.tolist(),
                "q01": (MEAN_S - 1).tolist(),
                "q99": (MEAN_S + 1).tolist(),
            },
            "actions": {
                "mean": MEAN_A.tolist(),
                "std": STD_A.tolist(),
                "q01": (MEAN_A - 1).tolist(),
                "q99": (MEAN_A + 1).tolist(),
            },
        }
    }
    (root / "libero_norm.json").write_text(json.dumps(stats))
    return root, sd


def authors_resize(frame):
    u8 = (frame * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    pil = Image.fromarray(u8).resize((224, 224), Image.BILINEAR).resize((SIZE, SIZE), Image.BILINEAR)
    return torch.from_numpy(np.array(pil)).permute(2, 0, 1).float() / 255


def authors_stats(stats: dict) -> tuple[torch.Tensor, ...]:
    """(state mean, state std, action mean, action std) as the authors' stats loader reads either format."""
    if "norm_stats" in stats:
        state, action = stats["norm_stats"]["state"], stats["norm_stats"]["actions"]
    else:  # a LeRobot dataset's meta/stats.json
        state, action = stats["observation.state"], stats["action"]
    return tuple(torch.tensor(s[k], dtype=torch.float32) for s in (state, action) for k in ("mean", "std"))


def reference_chunk(sd, vlm_dir, images, state, task, noise, stats, num_views=3):
    """Upstream forward from the documented equations. `images`: the cameras, in slot order; the other
    slots of their `num_views` are zero images that image_mask marks empty, as their data loader makes
    them."""
    vlm = AutoModelForImageTextToText.from_pretrained(vlm_dir).eval()
    vlm.load_state_dict({k[4:]: v for k, v in sd.items() if k.startswith("vlm.")})
    tok = AutoTokenizer.from_pretrained(vlm_dir)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    mean_s, std_s, mean_a, std_a = authors_stats(stats)
    b = state.shape[0]
    with torch.no_grad():
        slots = torch.zeros(b, num_views, 3, SIZE, SIZE)
        image_mask = torch.zeros(b, num_views, dtype=torch.bool)
        # each camera (B, 3, h, w) in [0, 1]: uint8 frames → PIL 224 (client) → PIL SIZE (server)
        for i, img in enumerate(images):
            slots[:, i] = (torch.stack([authors_resize(frame) for frame in img]) - mean) / std
            image_mask[:, i] = True
        # their model encodes only the views image_mask marks valid (a prefix of the slots): [views | text]
        feats = vlm.model.vision_model(pixel_values=slots[image_mask]).last_hidden_state
        tokens = vlm.model.connector(feats)  # (B · valid views, 36, D)
        views = tokens.reshape(b, -1, tokens.shape[-1])
        ids = torch.tensor([tok(task, padding="max_length", max_length=50, truncation=True)["input_ids"]] * b)
        text = vlm.model.text_model.get_input_embeddings()(ids)
        embeds = torch.cat([views, text], 1)
        z = vlm.model.text_model(
            inputs_embeds=embeds,
            attention_mask=torch.ones(embeds.shape[:2], dtype=torch.long),
            use_cache=False,
        ).last_hidden_state

        s = (state - mean_s) / (std_s + 1e-6)  # upstream z-score with std + 1e-6

        freqs = 100.0 ** (-torch.arange(16) / 16)
        x = noise.clone()
        for k in range(10):
            t = 1.0 - k / 10
            temb = torch.cat([torch.cos(t * freqs), torch.sin(t * freqs)]).expand(b, CHUNK, 32)
            v = authors_velocity(sd, torch.cat([x, s[:, None].expand(b, CHUNK, 8), temb], -1), z)
            x = x - 0.1 * v
        return x * (std_a + 1e-6) + mean_a  # upstream un-normalisation


def converted_chunk(out, obs, noise):
    """The converted checkpoint, loaded strictly, through its saved processors."""
    from lerobot.policies.factory import make_pre_post_processors

    policy = SimVLAPolicy.from_pretrained(out)  # strict: every key present, nothing unexpected
    pre, post = make_pre_post_processors(load_config(out), pretrained_path=str(out))
    return post(policy.predict_action_chunk(pre(dict(obs)), noise=noise))


TASK = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def test_converted_policy_matches_the_reference_forward(tmp_path, tiny_smolvlm):
    src, sd = upstream_checkpoint(tmp_path / "upstream", tiny_smolvlm)
    out = convert(str(src), str(src / "libero_norm.json"), str(tmp_path / "converted"), vlm=str(tiny_smolvlm))
    cfg = load_config(out)
    assert (cfg.mask_padding, cfg.normalization_eps, cfg.num_inference_steps, cfg.n_action_steps) == (
        False,
        1e-6,
        10,
        5,
    )
    assert cfg.cameras == ["observation.images.image", "observation.images.image2"]
    assert cfg.tokenizer_padding_side == "right"  # the authors' processor right-pads to max_length
    g = torch.Generator().manual_seed(3)
    images = [torch.rand(2, 3, 256, 256, generator=g), torch.rand(2, 3, 256, 256, generator=g)]
    state, noise = torch.randn(2, 8, generator=g), torch.randn(2, CHUNK, 7, generator=g)
    obs = {
        "observation.images.image": images[0],
        "observation.images.image2": images[1],
        "observation.state": state,
        "task": [TASK, TASK],
    }
    ours = converted_chunk(out, obs, noise)
    stats = json.loads((src / "libero_norm.json").read_text())
    diff = (ours - reference_chunk(sd, tiny_smolvlm, images, state, TASK, noise, stats)).abs().max().item()
    print(f"two views, authors' stats: max |ours - reference| = {diff:.2e}")
    assert diff <= 1e-5


def test_single_view_conversion_matches_the_authors_single_view_forward(
    tmp_path, tiny_smolvlm, tiny_dataset, capsys
):
    """Their LeRobot-data path trained with one camera and the dataset's meta/stats.json: `--cameras image`
    gives the VLM slot 0 alone, and LIBERO's wrist view (which the env renders too) changes nothing."""
    src, sd = upstream_checkpoint(tmp_path / "upstream", tiny_smolvlm)
    stats_file = tiny_dataset / "meta" / "stats.json"  # written by LeRobot for the dataset on disk
    out = convert(str(src), str(stats_file), str(tmp_path / "c"), vlm=str(tiny_smolvlm), cameras="image")
    assert "assumed two views" not in capsys.readouterr().out  # the camera mode was given
    cfg = load_config(out)
    assert cfg.cameras == ["observation.images.image"] and cfg.view_keys == cfg.cameras  # one slot
    assert "observation.images.image2" in cfg.image_features  # taken from the env, never read

    g = torch.Generator().manual_seed(4)
    image, wrist = torch.rand(2, 3, 256, 256, generator=g), torch.rand(2, 3, 256, 256, generator=g)
    state, noise = torch.randn(2, 8, generator=g), torch.randn(2, CHUNK, 7, generator=g)
    obs = {"observation.images.image": image, "observation.state": state, "task": [TASK, TASK]}
    ours = converted_chunk(out, obs | {"observation.images.image2": wrist}, noise)
    assert ours.shape == (2, CHUNK, 7)
    assert torch.equal(ours, converted_chunk(out, obs, noise))  # the same without the wrist view
    one = converted_chunk(out, {k: v[:1] for k, v in obs.items()}, noise[:1])
    assert one.shape == (1, CHUNK, 7) and torch.allclose(one, ours[:1], atol=1e-5)

    stats = json.loads(stats_file.read_text())
    expected = reference_chunk(sd, tiny_smolvlm, [image], state, TASK, noise, stats)  # slot 0 of 3
    diff = (ours - expected).abs().max().item()
    print(f"single view, LeRobot stats: max |ours - reference| = {diff:.2e}")
    assert diff <= 1e-5
    # the reference sees the camera: the same forward with the wrist view in slot 0 is another chunk
    swapped = reference_chunk(sd, tiny_smolvlm, [wrist], state, TASK, noise, stats)
    assert (ours - swapped).abs().max() > 1e-3


def test_every_upstream_weight_lands(tmp_path, tiny_smolvlm, capsys):
    src, sd = upstream_checkpoint(tmp_path / "upstream", tiny_smolvlm)
    main(
        [
            str(src),
            "--norm-stats",
            str(src / "libero_norm.json"),
            "--out",
            str(tmp_path / "c"),
            "--vlm",
            str(tiny_smolvlm),
        ]
    )
    # today's command, without --cameras: two views, and one line that says it assumed them
    (assumed,) = [line for line in capsys.readouterr().out.splitlines() if "assumed" in line]
    assert "two views" in assumed and "do not record" in assumed and "--cameras image" in assumed
    assert load_config(tmp_path / "c").cameras == ["observation.images.image", "observation.images.image2"]
    policy = SimVLAPolicy.from_pretrained(tmp_path / "c")
    ours = policy.state_dict()
    assert torch.equal(ours["model.head.context_proj.weight"], sd["transformer.vlm_proj.weight"])
    assert torch.equal(ours["model.head.blocks.1.attn.qkv.bias"], sd["transformer.blocks.1.attn.qkv.bias"])
    assert torch.equal(
        ours["model.vlm.model.text_model.layers.0.mlp.up_proj.weight"],
        sd["vlm.model.text_model.layers.0.mlp.up_proj.weight"],
    )
    assert not any("lm_head" in k for k in ours)  # the unused LM head is dropped on purpose


@pytest.mark.parametrize(
    "change,message",
    [
        ({"use_adaln": True}, "use_adaln"),
        ({"action_mode": "ee6d"}, "action_mode"),
        ({"model_type": "xvla"}, "smolvlm_vla"),
    ],
)
def test_refuses_configs_it_cannot_express(tmp_path, tiny_smolvlm, change, message):
    src, _ = upstream_checkpoint(tmp_path / "up", tiny_smolvlm, **change)
    with pytest.raises(ValueError, match=message):
        convert(str(src), str(src / "libero_norm.json"), str(tmp_path / "c"), vlm=str(tiny_smolvlm))


def test_refuses_missing_or_unknown_weights(tmp_path, tiny_smolvlm):
    from safetensors.torch import load_file

    src, sd = upstream_checkpoint(tmp_path / "up", tiny_smolvlm)
    extra = dict(sd, **{"transformer.extra_gate.weight": torch.zeros(3)})
    save_file({k: v.contiguous() for k, v in extra.items()}, str(src / "model.safetensors"))
    with pytest.raises(ValueError, match="extra_gate"):
        convert(str(src), str(src / "libero_norm.json"), str(tmp_path / "c"), vlm=str(tiny_smolvlm))
    missing = {
        k: v
        for k, v in load_file(src / "model.safetensors").items()
        if k not in ("transformer.norm.bias", "transformer.extra_gate.weight")
    }
    save_file(missing, str(src / "model.safetensors"))
    with pytest.raises(ValueError, match="head.norm.bias"):
        convert(str(src), str(src / "libero_norm.json"), str(tmp_path / "c"), vlm=str(tiny_smolvlm))


def test_refuses_to_write_over_the_authors_checkpoint(tmp_path, tiny_smolvlm):
    src, _ = upstream_checkpoint(tmp_path / "up", tiny_smolvlm)
    before = (src / "model.safetensors").read_bytes()
    with pytest.raises(ValueError, match="is the authors' checkpoint itself"):
        convert(str(src), str(src / "libero_norm.json"), str(src), vlm=str(tiny_smolvlm))
    assert (src / "model.safetensors").read_bytes() == before


@pytest.mark.parametrize(
    "text,message",
    [
        ('{"mean": [0.0]}', r"top-level keys \['mean'\]"),
        ('{"action": {"mean": [0.0], "std": [1.0]}}', r"top-level keys \['action'\]"),  # LeRobot's, no state
        ('{"norm_stats": {"state": {"mean": [0.0]}}}', r"top-level keys \['norm_stats'\]"),  # no actions
        ("[1, 2, 3]", r"top-level keys \[\]"),
        ("mean: 0", "cannot be read as JSON"),
    ],
)
def test_refuses_a_stats_file_of_neither_format(tmp_path, tiny_smolvlm, text, message):
    src, _ = upstream_checkpoint(tmp_path / "up", tiny_smolvlm)
    (tmp_path / "stats.json").write_text(text)
    with pytest.raises(ValueError, match=message) as e:
        main([str(src), "--norm-stats", str(tmp_path / "stats.json"), "--out", str(tmp_path / "c")])
    for accepted in ("{'norm_stats': {'state': …, 'actions': …}}", "meta/stats.json holding both"):
        assert accepted in str(e.value)  # both formats named
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    "cameras,config,message",
    [
        ("wrist", {}, r"unknown camera\(s\) \['wrist'\].*--cameras image for a single-view"),
        ("image,observation.images.image", {}, "a camera given twice"),
        ("image,image2", {"num_views": 1}, "num_views=1 view slots: give at most 1"),
    ],
)
def test_refuses_cameras_the_config_cannot_take(tmp_path, tiny_smolvlm, cameras, config, message):
    src, _ = upstream_checkpoint(tmp_path / "up", tiny_smolvlm, **config)
    with pytest.raises(ValueError, match=message):
        convert(str(src), str(src / "libero_norm.json"), str(tmp_path / "c"), str(tiny_smolvlm), cameras)
    assert not (tmp_path / "c").exists()
