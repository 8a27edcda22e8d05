"""simvla-convert on SimVLA 2.0 checkpoints of the authors' layout (config.json with model_type "simvla2",
model.safetensors, norm_stats.json), at tiny size, against a reference of their `generate_actions`.

The reference is written from their documented behaviour (docs/simvla2.md), with plain tensor ops and the
Hugging Face SigLIP tower called directly; it shares no code with the policy. Two cases: two LIBERO views with
z-score stats, one Bridge view with quantile stats and the text mask on, and one Fractal view, whose model
reads an all-zero proprio (ours is given a random state). Each flip of a rule that changes results silently
(SigLIP's 0.5/0.5 statistics, no antialias, the text mask, Bridge's action stats, Fractal's zero proprio)
must fail the match.
"""

import dataclasses
import json
import math

import pytest
import torch
import torch.nn.functional as F
from conftest import TWO_STEPS, run_cli
from lerobot.policies.factory import make_pre_post_processors
from safetensors.torch import save_file
from test_convert import DEPTH, HEADS, H, authors_transformer, authors_velocity
from transformers import AutoTokenizer, SiglipVisionModel

from lerobot_policy_simvla import SimVLA2Policy
from lerobot_policy_simvla.checkpoint import load_config
from lerobot_policy_simvla.tools import convert_simvla2
from lerobot_policy_simvla.tools.convert import main

SIZE, EPS = 64, 1e-6  # H, DEPTH, HEADS: the authors' transformer of test_convert
RESIZE = F.interpolate  # theirs, held here: the antialias flip replaces torch's for the policy alone
IMAGENET = (torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225]))
TASK = "put the carrot on the plate"
CASES = {  # mode: (cameras, state dim, chunk, quantile, text mask, Euler steps, frame side)
    "libero": (["image", "image2"], 8, 10, False, False, 10, 96),
    "bridge": (["image_0"], 7, 30, True, True, 30, 100),
    "fractal": (["image"], 7, 30, False, False, 30, 80),
}


def stats_entry(dim, shift, g):
    mean = torch.randn(dim, generator=g) * 0.3 + shift
    return {
        "mean": mean.tolist(),
        "std": (torch.rand(dim, generator=g) * 0.5 + 0.1).tolist(),
        "q01": (mean - 1).tolist(),
        "q99": (mean + torch.rand(dim, generator=g) + 0.5).tolist(),
    }


def their_checkpoint(root, siglip, tokenizer, mode):
    """Their layout: SiglipVisionModel without its head under `vision_model.`, the text embedding, the
    action transformer under `transformer.`; norm_stats.json beside (Bridge's `action` entry differs from its
    `state` one, as it is ignored)."""
    cameras, state_dim, chunk, quantile, _, _, _ = CASES[mode]
    root.mkdir(parents=True)
    g = torch.Generator().manual_seed(0)

    def rnd(*shape, s=0.2):
        return torch.randn(*shape, generator=g) * s

    tower = SiglipVisionModel.from_pretrained(siglip)
    sd = {f"vision_model.{k}": v.clone() for k, v in tower.state_dict().items() if ".head." not in k}
    vocab = len(AutoTokenizer.from_pretrained(tokenizer))
    sd["text_embedding.weight"] = torch.randn(vocab, H, generator=g)
    sd |= authors_transformer(rnd, context_width=H, state_dim=state_dim)
    save_file({k: v.contiguous() for k, v in sd.items()}, str(root / "model.safetensors"))
    config = dict(
        model_type="simvla2",
        siglip_model_path=str(siglip),
        tokenizer_name=str(tokenizer),
        vocab_size=vocab,
        hidden_size=H,
        depth=DEPTH,
        num_heads=HEADS,
        mlp_ratio=4.0,
        dim_time=32,
        max_len_seq=512,
        num_actions=chunk,
        action_mode=mode,
        use_quantile_norm=quantile,
        image_size=SIZE,
        num_views=3,
    )
    (root / "config.json").write_text(json.dumps(config))
    action_key = "actions" if mode == "libero" else "action"
    stats = {"state": stats_entry(state_dim, 0.0, g), action_key: stats_entry(7, 2.0, g)}
    (root / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
    return sd, stats


def generate_actions(sd, siglip, tokenizer, mode, frames, state, noise, stats):
    """Their inference: uint8 frames / 255, bicubic antialiased to the tower's size, ImageNet mean/std; the
    real views' last_hidden_state then the 50 text embeddings; the action transformer (actions first, learned
    positions, key padding only with the text mask); Euler from t = 1 while t > −dt/2; their un-normalisation
    (Bridge: with the state stats). Fractal's proprio is all zeros, as their client sends and they train."""
    _, state_dim, chunk, quantile, text_mask, steps, _ = CASES[mode]
    state = torch.zeros_like(state) if mode == "fractal" else state
    tower = SiglipVisionModel.from_pretrained(siglip).eval()
    del tower.vision_model.head
    tower.vision_model.use_head = False
    tower.load_state_dict(
        {k[len("vision_model.") :]: v for k, v in sd.items() if k.startswith("vision_model.")}
    )
    b = state.shape[0]
    mean, std = (s.view(1, 3, 1, 1) for s in IMAGENET)
    with torch.no_grad():
        views = []
        for u8 in frames:  # (B, h, w, 3) uint8
            x = u8.permute(0, 3, 1, 2).float() / 255.0
            x = RESIZE(x, size=(SIZE, SIZE), mode="bicubic", align_corners=False, antialias=True)
            views.append((x - mean) / std)
        feats = tower(pixel_values=torch.cat(views), interpolate_pos_encoding=True).last_hidden_state
        feats = (
            feats.view(len(frames), b, -1, H).transpose(0, 1).reshape(b, -1, H)
        )  # per sample: views in order
        enc = AutoTokenizer.from_pretrained(tokenizer)(
            [TASK] * b, padding="max_length", max_length=50, truncation=True, return_tensors="pt"
        )
        z = torch.cat([feats, F.embedding(enc["input_ids"], sd["text_embedding.weight"])], 1)
        valid = None
        if text_mask:
            ones = torch.ones(b, chunk + feats.shape[1], dtype=torch.bool)
            valid = torch.cat([ones, enc["attention_mask"].bool()], 1)[:, None, None, :]

        s_stats = {k: torch.tensor(v) for k, v in stats["state"].items()}
        action_key = "actions" if mode == "libero" else "action"
        a_stats = s_stats if mode == "bridge" else {k: torch.tensor(v) for k, v in stats[action_key].items()}
        if quantile:
            s = (state - s_stats["q01"]) / (s_stats["q99"] - s_stats["q01"] + EPS) * 2 - 1
        else:
            s = (state - s_stats["mean"]) / (s_stats["std"] + EPS)

        x, t, dt = noise.clone(), 1.0, -1.0 / steps
        freqs = torch.exp(-math.log(100) * torch.arange(16, dtype=torch.float32) / 16)
        while t > -dt / 2:
            args = torch.full((b,), t)[:, None] * freqs[None]
            temb = torch.cat([args.cos(), args.sin()], -1)[:, None].expand(b, chunk, 32)
            action_inputs = torch.cat([x, s[:, None].expand(b, chunk, state_dim), temb], -1)
            x = x + dt * authors_velocity(sd, action_inputs, z, valid)
            t = t + dt
        if quantile:
            return (x + 1) / 2 * (a_stats["q99"] - a_stats["q01"] + EPS) + a_stats["q01"]
        return x * (a_stats["std"] + EPS) + a_stats["mean"]


def ours(out, mode, frames, state, noise):
    """The converted checkpoint, loaded strictly, through its saved processors (as lerobot-eval runs it)."""
    policy = SimVLA2Policy.from_pretrained(out)
    pre, post = make_pre_post_processors(load_config(out), pretrained_path=str(out))
    obs = {
        f"observation.images.{c}": u8.permute(0, 3, 1, 2).float() / 255
        for c, u8 in zip(CASES[mode][0], frames, strict=True)
    }
    obs |= {"observation.state": state, "task": [TASK] * state.shape[0]}
    return post(policy.predict_action_chunk(pre(obs), noise=noise))


def inputs(mode):
    cameras, state_dim, chunk, _, _, _, side = CASES[mode]
    g = torch.Generator().manual_seed(7)
    frames = [torch.randint(0, 256, (2, side, side, 3), generator=g, dtype=torch.uint8) for _ in cameras]
    return frames, torch.randn(2, state_dim, generator=g), torch.randn(2, chunk, 7, generator=g)


def parity(tmp_path, siglip, tokenizer, mode, text_mask=None, **checks) -> float:
    """max |ours − theirs| / max(1, max |theirs|) for `mode`'s case; `text_mask` overrides the case's."""
    src = tmp_path / f"{mode}_theirs"
    sd, stats = their_checkpoint(src, siglip, tokenizer, mode)
    mask = CASES[mode][4] if text_mask is None else text_mask
    args = [str(src), "--out", str(tmp_path / f"{mode}_ours")] + (["--text-mask"] if mask else [])
    main(args)
    frames, state, noise = inputs(mode)
    theirs = generate_actions(sd, siglip, tokenizer, mode, frames, state, noise, stats)
    diff = (ours(tmp_path / f"{mode}_ours", mode, frames, state, noise) - theirs).abs().max().item()
    return diff / max(1.0, theirs.abs().max().item())


@pytest.mark.parametrize("mode", sorted(CASES))
def test_converted_chunk_matches_their_generate_actions(mode, tmp_path, tiny_siglip, tiny_wordpiece, capsys):
    error = parity(tmp_path, tiny_siglip, tiny_wordpiece, mode)
    print(f"{mode}: max |ours - theirs| / max(1, max |theirs|) = {error:.2e}")
    assert error <= 1e-5
    config = load_config(tmp_path / f"{mode}_ours")
    assert config.absolute_pose_actions == (mode != "libero") and config.mask_padding == CASES[mode][4]
    cameras = [f"observation.images.{c}" for c in CASES[mode][0]]  # the default, printed
    assert f"assumed cameras {cameras} for action_mode {mode!r}" in capsys.readouterr().out


def flip_imagenet_to_siglip(monkeypatch):
    real = convert_simvla2.simvla2_config
    siglip = dict(image_mean=(0.5,) * 3, image_std=(0.5,) * 3)
    monkeypatch.setattr(convert_simvla2, "simvla2_config", lambda *a: dataclasses.replace(real(*a), **siglip))


def flip_antialias(monkeypatch):
    from lerobot_policy_simvla import vlm

    real = F.interpolate
    monkeypatch.setattr(vlm.F, "interpolate", lambda *a, **k: real(*a, **(k | {"antialias": False})))


def flip_bridge_action_stats(monkeypatch):
    real = convert_simvla2.read_stats

    def own_stats(path, mode):
        stats = real(path, mode)
        action = json.loads(path.read_text())["norm_stats"]["action"]
        stats["action"] = {k: torch.tensor(v) for k, v in action.items()}
        return stats

    monkeypatch.setattr(convert_simvla2, "read_stats", own_stats)


def flip_fractal_reads_the_state(monkeypatch):
    monkeypatch.setattr(convert_simvla2, "fold_zero_proprio", lambda *a: None)


@pytest.mark.parametrize(
    "mode,flip",
    [
        ("libero", flip_imagenet_to_siglip),
        ("libero", flip_antialias),
        ("bridge", "text_mask"),
        ("libero", "text_mask"),
        ("bridge", flip_bridge_action_stats),
        ("fractal", flip_fractal_reads_the_state),
    ],
    ids=[
        "siglip_mean_std",
        "no_antialias",
        "bridge_text_mask_off",
        "libero_text_mask_on",
        "bridge_own_stats",
        "fractal_reads_the_state",
    ],
)
def test_each_silent_rule_flipped_fails_parity(
    mode, flip, tmp_path, tiny_siglip, tiny_wordpiece, monkeypatch
):
    text_mask = None
    if flip == "text_mask":
        text_mask = not CASES[mode][4]
    else:
        flip(monkeypatch)
    error = parity(tmp_path, tiny_siglip, tiny_wordpiece, mode, text_mask)
    print(f"{mode}, {getattr(flip, '__name__', flip)} flipped: relative max diff {error:.2e}")
    assert error > 1e-5


def test_every_weight_lands_or_it_refuses(tmp_path, tiny_siglip, tiny_wordpiece):
    from safetensors.torch import load_file

    src = tmp_path / "theirs"
    their_checkpoint(src, tiny_siglip, tiny_wordpiece, "libero")
    weights = load_file(src / "model.safetensors")
    save_file(weights | {"transformer.gate.weight": torch.zeros(2)}, str(src / "model.safetensors"))
    with pytest.raises(ValueError, match=r"unexpected weights \['model.head.gate.weight'\]"):
        main([str(src), "--out", str(tmp_path / "a")])
    save_file(
        {k: v for k, v in weights.items() if k != "text_embedding.weight"}, str(src / "model.safetensors")
    )
    with pytest.raises(ValueError, match="text_embedding"):
        main([str(src), "--out", str(tmp_path / "b")])
    config = json.loads((src / "config.json").read_text())
    (src / "config.json").write_text(json.dumps(config | {"action_mode": "calvin"}))
    with pytest.raises(ValueError, match="20-d two-arm rot6d"):
        main([str(src), "--out", str(tmp_path / "c")])
    assert not any((tmp_path / d).exists() for d in "abc")


def test_offline_load_cameras_and_fine_tune(tmp_path, tiny_siglip, tiny_wordpiece, tiny_dataset, capsys):
    """`--vision`/`--tokenizer` replace their config's sources (here: hub ids that cannot be reached), the
    camera default is printed, and the result loads with HF_HUB_OFFLINE=1 and fine-tunes with
    `lerobot-train --policy.path`."""
    src = tmp_path / "theirs"
    their_checkpoint(src, tiny_siglip, tiny_wordpiece, "libero")
    config = json.loads((src / "config.json").read_text())
    hub_ids = {"siglip_model_path": "google/siglip2-large-patch16-256", "tokenizer_name": "bert-base-uncased"}
    (src / "config.json").write_text(json.dumps(config | hub_ids))
    out = tmp_path / "ours"
    main([str(src), "--out", str(out), "--vision", str(tiny_siglip), "--tokenizer", str(tiny_wordpiece)])
    assert (
        "assumed cameras ['observation.images.image', 'observation.images.image2']" in capsys.readouterr().out
    )
    saved = json.loads((out / "config.json").read_text())
    assert saved["type"] == "simvla2" and saved["action_target_offset"] == 1
    run_cli(
        "lerobot-train",
        f"--policy.path={out}",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        *TWO_STEPS,
        f"--output_dir={tmp_path / 'ft'}",
        env={"HF_HUB_OFFLINE": "1"},
    )
    tuned = SimVLA2Policy.from_pretrained(tmp_path / "ft" / "checkpoints" / "last" / "pretrained_model")
    assert int(tuned.training_forward_passes) == 2
    main([str(src), "--out", str(tmp_path / "one"), "--vision", str(tiny_siglip), "--tokenizer",
          str(tiny_wordpiece), "--cameras", "image2"])  # fmt: skip
    assert load_config(tmp_path / "one").cameras == ["observation.images.image2"]


def test_fractal_stats_fall_back_each_way(tmp_path):
    """Fractal's rule: its action's stats are under `action` (not LIBERO's `actions`), and a missing state or
    action entry takes the other's."""
    file = tmp_path / "norm_stats.json"

    def means(**entries):
        file.write_text(
            json.dumps({k: {s: [v] * 7 for s in ("mean", "std", "q01", "q99")} for k, v in entries.items()})
        )
        stats = convert_simvla2.read_stats(file, "fractal")
        return stats["observation.state"]["mean"][0].item(), stats["action"]["mean"][0].item()

    assert means(state=2.0, action=1.0) == (2.0, 1.0)
    assert means(action=1.0) == (1.0, 1.0) and means(state=2.0) == (2.0, 2.0)
    assert means(state=2.0, actions=3.0) == (2.0, 2.0)
