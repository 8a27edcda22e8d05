"""Converter for the authors' release, on a synthetic checkpoint laid out exactly like
YuankaiLuo/SimVLA-LIBERO.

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


def upstream_checkpoint(root, vlm_dir, **config_overrides):
    root.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)

    def rnd(*shape, s=0.2):
        return torch.randn(*shape, generator=g) * s

    vlm = AutoModelForImageTextToText.from_pretrained(vlm_dir)
    sd = {f"vlm.{k}": v.clone() for k, v in vlm.state_dict().items()}
    width = vlm.config.text_config.hidden_size
    sd |= {
        "transformer.pos_emb": rnd(1, 512, H, s=0.02),
        "transformer.action_encoder.weight": rnd(H, 7 + 8 + 32),
        "transformer.action_encoder.bias": rnd(H),
        "transformer.vlm_proj.weight": rnd(H, width),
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


def reference_chunk(sd, vlm_dir, images, state, task, noise):
    """Upstream forward from the documented equations."""
    vlm = AutoModelForImageTextToText.from_pretrained(vlm_dir).eval()
    vlm.load_state_dict({k[4:]: v for k, v in sd.items() if k.startswith("vlm.")})
    tok = AutoTokenizer.from_pretrained(vlm_dir)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        views = []
        for img in images:  # each (B, 3, h, w) in [0, 1]: uint8 frames → PIL 224 (client) → PIL SIZE (server)
            x = torch.stack([authors_resize(frame) for frame in img])
            feats = vlm.model.vision_model(pixel_values=(x - mean) / std).last_hidden_state
            views.append(vlm.model.connector(feats))
        ids = torch.tensor(
            [tok(task, padding="max_length", max_length=50, truncation=True)["input_ids"]] * state.shape[0]
        )
        text = vlm.model.text_model.get_input_embeddings()(ids)
        z = vlm.model.text_model(
            inputs_embeds=torch.cat(views + [text], 1), use_cache=False
        ).last_hidden_state

        s = (state - MEAN_S) / (STD_S + 1e-6)  # upstream z-score with std + 1e-6

        def lin(x, name):
            return x @ sd[name + ".weight"].T + sd[name + ".bias"]

        def ln(x, name):
            return F.layer_norm(x, (H,), sd[name + ".weight"], sd[name + ".bias"], eps=1e-5)

        freqs = 100.0 ** (-torch.arange(16) / 16)
        x, b = noise.clone(), state.shape[0]
        for k in range(10):
            t = 1.0 - k / 10
            temb = torch.cat([torch.cos(t * freqs), torch.sin(t * freqs)]).expand(b, CHUNK, 32)
            act = lin(torch.cat([x, s[:, None].expand(b, CHUNK, 8), temb], -1), "transformer.action_encoder")
            seq = torch.cat([act, lin(z, "transformer.vlm_proj")], 1)
            seq = seq + sd["transformer.pos_emb"][:, : seq.shape[1]]
            n, hd = seq.shape[1], H // HEADS
            for i in range(DEPTH):
                p = f"transformer.blocks.{i}."
                qkv = (
                    lin(ln(seq, p + "norm1"), p + "attn.qkv").view(b, n, 3, HEADS, hd).permute(2, 0, 3, 1, 4)
                )
                att = torch.softmax(qkv[0] @ qkv[1].transpose(-1, -2) / math.sqrt(hd), -1) @ qkv[2]
                seq = seq + lin(att.transpose(1, 2).reshape(b, n, H), p + "attn.proj")
                hidden = F.gelu(lin(ln(seq, p + "norm2"), p + "mlp.fc1"), approximate="tanh")
                seq = seq + lin(hidden, p + "mlp.fc2")
            v = lin(ln(seq[:, :CHUNK], "transformer.norm"), "transformer.action_decoder")
            x = x - 0.1 * v
        return x * STD_A + MEAN_A  # un-normalise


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
    policy = SimVLAPolicy.from_pretrained(out)  # strict: every key present, nothing unexpected

    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(cfg, pretrained_path=str(out))
    g = torch.Generator().manual_seed(3)
    images = [torch.rand(2, 3, 256, 256, generator=g), torch.rand(2, 3, 256, 256, generator=g)]
    state, noise = torch.randn(2, 8, generator=g), torch.randn(2, CHUNK, 7, generator=g)
    task = "pick up the black bowl between the plate and the ramekin and place it on the plate"
    obs = {
        "observation.images.image": images[0],
        "observation.images.image2": images[1],
        "observation.state": state,
        "task": [task, task],
    }
    ours = post(policy.predict_action_chunk(pre(obs), noise=noise))
    expected = reference_chunk(sd, tiny_smolvlm, images, state, task, noise)
    assert torch.allclose(ours, expected, atol=1e-4), (ours - expected).abs().max()


def test_every_upstream_weight_lands(tmp_path, tiny_smolvlm):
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
