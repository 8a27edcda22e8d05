"""Build Hugging Face VLM directories offline: random weights, real architectures.

A directory written here loads with transformers' Auto* classes exactly like a hub snapshot, so
`--policy.vlm_model_name=<dir> --policy.load_vlm_weights=false` exercises the same code path as the
real `HuggingFaceTB/SmolVLM-500M-Instruct`. Used by the tests, the quick-start and the benchmark;
with internet access none of this is needed.
"""

import argparse
from pathlib import Path

from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors
from transformers import (
    Florence2Config,
    Idefics3Config,
    PreTrainedTokenizerFast,
    SiglipConfig,
    SiglipVisionConfig,
    SmolVLMConfig,
)

# SmolVLM-500M-Instruct (Idefics3): SigLIP-B/16 vision, pixel-shuffle ×4 connector, SmolLM2-360M text.
SMOLVLM_500M_TEXT = dict(
    model_type="llama",
    vocab_size=49280,
    hidden_size=960,
    intermediate_size=2560,
    num_hidden_layers=32,
    num_attention_heads=15,
    num_key_value_heads=5,
    head_dim=64,
    hidden_act="silu",
    max_position_embeddings=8192,
    rms_norm_eps=1e-5,
    rope_theta=100000.0,
    tie_word_embeddings=False,
    pad_token_id=2,
    bos_token_id=1,
    eos_token_id=2,
)
SMOLVLM_500M_VISION = dict(
    hidden_size=768,
    intermediate_size=3072,
    num_hidden_layers=12,
    num_attention_heads=12,
    image_size=512,
    patch_size=16,
    hidden_act="gelu_pytorch_tanh",
    layer_norm_eps=1e-6,
)
SMOLVLM_IMAGE_TOKEN_ID = 49190

_SMOL_SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]  # ids 0, 1, 2 as in SmolLM2
_BART_SPECIAL = ["<s>", "<pad>", "</s>", "<unk>"]  # ids 0..3 as in BART
_SMOLVLM2_TOKEN_ROLES = {
    "global_image_token": "<global-img>",
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def smolvlm_500m_config(config_class=Idefics3Config, **overrides) -> Idefics3Config:
    """SmolVLM-500M's dimensions; `config_class=SmolVLMConfig` gives SmolVLA's backbone family (SmolVLM2)."""
    defaults = dict(
        scale_factor=4, image_token_id=SMOLVLM_IMAGE_TOKEN_ID, tie_word_embeddings=False, pad_token_id=2
    )
    return config_class(
        text_config=dict(SMOLVLM_500M_TEXT), vision_config=dict(SMOLVLM_500M_VISION), **(defaults | overrides)
    )


def tiny_smolvlm_config(
    vocab_size: int, image_token_id: int, image_size: int = 64, config_class=Idefics3Config
) -> Idefics3Config:
    """Same classes as SmolVLM-500M, tiny dims: patch 8 × pixel-shuffle 2 = a 16 px grid."""
    return config_class(
        text_config=dict(
            model_type="llama",
            vocab_size=vocab_size,
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=16,
            max_position_embeddings=512,
            rms_norm_eps=1e-5,
            rope_theta=100000.0,
            pad_token_id=2,
            tie_word_embeddings=False,
        ),
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=image_size,
            patch_size=8,
        ),
        scale_factor=2,
        image_token_id=image_token_id,
        pad_token_id=2,
        tie_word_embeddings=False,
    )


def florence2_config(size: str = "large") -> Florence2Config:
    """Florence-2 base/large architecture (DaViT + BART), as used by the paper's Florence-2 ablation."""
    if size not in ("base", "large"):
        raise ValueError(f"Florence-2 size must be 'base' or 'large', got {size!r}")
    dims, d, layers, heads, ffn = (
        ([128, 256, 512, 1024], 768, 6, 12, 3072)
        if size == "base"
        else ([256, 512, 1024, 2048], 1024, 12, 16, 4096)
    )
    vision = dict(
        embed_dim=dims,
        num_heads=[x // 32 for x in dims],
        num_groups=[x // 32 for x in dims],
        depths=[1, 1, 9, 1],
        window_size=12,
        projection_dim=d,
        max_position_embeddings=50,
        max_temporal_embeddings=100,
        drop_path_rate=0.1,
    )
    text = dict(
        model_type="bart",
        vocab_size=51328,
        d_model=d,
        encoder_layers=layers,
        decoder_layers=layers,
        encoder_attention_heads=heads,
        decoder_attention_heads=heads,
        encoder_ffn_dim=ffn,
        decoder_ffn_dim=ffn,
        max_position_embeddings=1024,
        pad_token_id=1,
        bos_token_id=0,
        eos_token_id=2,
        decoder_start_token_id=2,
    )
    return Florence2Config(
        vision_config=vision,
        text_config=text,
        image_token_id=51289,
        pad_token_id=1,
        bos_token_id=0,
        eos_token_id=2,
    )


def tiny_florence2_config(vocab_size: int, image_token_id: int) -> Florence2Config:
    return Florence2Config(
        vision_config=dict(
            embed_dim=[16, 32, 48, 64],
            num_heads=[1, 2, 3, 4],
            num_groups=[1, 2, 3, 4],
            depths=[1, 1, 1, 1],
            window_size=2,
            projection_dim=64,
            max_position_embeddings=16,
            max_temporal_embeddings=4,
            drop_path_rate=0.0,
        ),
        text_config=dict(
            model_type="bart",
            vocab_size=vocab_size,
            d_model=64,
            encoder_layers=2,
            decoder_layers=1,
            encoder_attention_heads=4,
            decoder_attention_heads=4,
            encoder_ffn_dim=128,
            decoder_ffn_dim=128,
            max_position_embeddings=256,
            pad_token_id=1,
            bos_token_id=0,
            eos_token_id=2,
            decoder_start_token_id=2,
        ),
        image_token_id=image_token_id,
        pad_token_id=1,
        bos_token_id=0,
        eos_token_id=2,
    )


def byte_tokenizer(special: list[str], extra: list[str], **special_roles) -> PreTrainedTokenizerFast:
    """Byte-level BPE without merges: every string is encodable, ids of `special` are 0..n-1."""
    vocab = {tok: i for i, tok in enumerate(special)}
    for ch in sorted(pre_tokenizers.ByteLevel.alphabet()):
        vocab[ch] = len(vocab)
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in extra])
    return PreTrainedTokenizerFast(tokenizer_object=tok, model_max_length=8192, **special_roles)


def _round_vocab(n: int) -> int:
    return (n + 63) // 64 * 64


def build_tiny_smolvlm(out_dir: str | Path, seed: int = 0) -> Path:
    """Write a random-weight tiny Idefics3/SmolVLM model + tokenizer that AutoModel/AutoTokenizer load."""
    import torch
    from transformers import AutoModelForImageTextToText

    out_dir = Path(out_dir)
    tok = byte_tokenizer(
        _SMOL_SPECIAL,
        ["<fake_token_around_image>", "<image>", "<end_of_utterance>"],
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        pad_token="<|im_end|>",
        unk_token="<|endoftext|>",
    )
    torch.manual_seed(seed)
    config = tiny_smolvlm_config(_round_vocab(len(tok)), tok.convert_tokens_to_ids("<image>"))
    AutoModelForImageTextToText.from_config(config).save_pretrained(out_dir)
    tok.save_pretrained(out_dir)
    return out_dir


def smolvlm2_tokenizer() -> PreTrainedTokenizerFast:
    """SmolVLM2's special tokens with their roles: SmolVLA reads the fake and global image token ids off its
    tokenizer."""
    return byte_tokenizer(
        _SMOL_SPECIAL,
        list(_SMOLVLM2_TOKEN_ROLES.values()),
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        pad_token="<|im_end|>",
        unk_token="<|endoftext|>",
        extra_special_tokens=_SMOLVLM2_TOKEN_ROLES,
    )


def smolvlm2_processor(tokenizer: PreTrainedTokenizerFast, image_size: int, image_seq_len: int):
    """The processor SmolVLA loads from its `vlm_model_name` (one image tile of `image_size` px)."""
    from transformers import SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor
    from transformers.models.smolvlm.processing_smolvlm import DEFAULT_CHAT_TEMPLATE

    size = {"longest_edge": image_size}
    return SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(do_image_splitting=False, size=size, max_image_size=size),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=image_seq_len,
        chat_template=DEFAULT_CHAT_TEMPLATE,
    )


def build_tiny_smolvlm2(out_dir: str | Path) -> Path:
    """SmolVLA's backbone family (SmolVLM2: config and processor, no weights) at the tiny SmolVLM's
    dimensions: SmolVLA builds it with random weights (`load_vlm_weights=False`)."""
    tok = smolvlm2_tokenizer()
    config = tiny_smolvlm_config(
        _round_vocab(len(tok)), tok.convert_tokens_to_ids("<image>"), config_class=SmolVLMConfig
    )
    config.save_pretrained(out_dir)
    grid = config.vision_config.image_size // config.vision_config.patch_size // config.scale_factor
    smolvlm2_processor(tok, config.vision_config.image_size, image_seq_len=grid**2).save_pretrained(out_dir)
    return Path(out_dir)


def build_tiny_florence2(out_dir: str | Path, seed: int = 0) -> Path:
    import torch
    from transformers import Florence2ForConditionalGeneration

    out_dir = Path(out_dir)
    tok = byte_tokenizer(
        _BART_SPECIAL, ["<image>"], bos_token="<s>", eos_token="</s>", pad_token="<pad>", unk_token="<unk>"
    )
    torch.manual_seed(seed)
    config = tiny_florence2_config(_round_vocab(len(tok)), tok.convert_tokens_to_ids("<image>"))
    Florence2ForConditionalGeneration(config).save_pretrained(out_dir)
    tok.save_pretrained(out_dir)
    return out_dir


# google/siglip2-large-patch16-256, SimVLA 2.0's tower (a SiglipModel checkpoint): ViT-L/16 at 256 px.
SIGLIP2_LARGE_VISION = dict(
    hidden_size=1024,
    intermediate_size=4096,
    num_hidden_layers=24,
    num_attention_heads=16,
    image_size=256,
    patch_size=16,
    hidden_act="gelu_pytorch_tanh",
    layer_norm_eps=1e-6,
)
BERT_UNCASED_VOCAB = 30522  # bert-base-uncased's vocabulary size, SimVLA 2.0's instruction embedding rows
_BERT_SPECIAL = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
_WORDS = (  # noqa: SIM905 (60 words: a list literal of them would take 60 lines)
    "a an the of to in on into onto from and it its put pick up place move open close turn push pull lift "
    "black white red green blue yellow bowl plate cup mug pot pan lid stove drawer cabinet basket towel "
    "carrot eggplant spoon cube block between left right top bottom front back next near ramekin"
).split()


def build_tiny_siglip(out_dir: str | Path, seed: int = 0) -> Path:
    """A full SigLIP (text and vision towers, random weights) of the real classes at tiny width: 64 px views
    of 16 px patches (16 tokens per view, width 32). SimVLA 2.0 keeps its vision tower alone."""
    import torch
    from transformers import SiglipModel

    torch.manual_seed(seed)
    config = SiglipConfig(
        text_config=dict(
            vocab_size=128,
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            max_position_embeddings=64,
        ),
        vision_config=dict(
            hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, image_size=64,
            patch_size=16,
        ),
    )  # fmt: skip
    SiglipModel(config).save_pretrained(out_dir)
    return Path(out_dir)


def siglip2_large_vision_dir(out_dir: str | Path) -> Path:
    """SimVLA 2.0's tower as a config alone (random weights, `load_vlm_weights=False`): the benchmark's."""
    SiglipVisionConfig(**SIGLIP2_LARGE_VISION).save_pretrained(out_dir)
    return Path(out_dir)


def build_wordpiece_tokenizer(out_dir: str | Path, vocab_size: int | None = None) -> Path:
    """An uncased BERT WordPiece tokenizer (BERT's normaliser, pre-tokeniser, `[CLS] … [SEP]` template and
    special tokens) over a small vocabulary: a few words plus every letter, digit and ASCII punctuation mark,
    alone and as a `##` continuation, so any ASCII instruction encodes. `vocab_size` pads it with BERT's
    `[unusedN]` tokens to that many rows (30522: bert-base-uncased's)."""
    chars = [chr(c) for c in range(33, 127) if not chr(c).isupper()]
    vocab = list(dict.fromkeys(_BERT_SPECIAL + _WORDS + chars + [f"##{c}" for c in chars if c.isalnum()]))
    vocab += [f"[unused{i}]" for i in range(max(0, (vocab_size or 0) - len(vocab)))]
    ids = {tok: i for i, tok in enumerate(vocab)}
    tok = Tokenizer(models.WordPiece(vocab=ids, unk_token="[UNK]"))
    tok.normalizer = normalizers.BertNormalizer(lowercase=True)
    tok.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tok.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", ids["[CLS]"]), ("[SEP]", ids["[SEP]"])]
    )
    tok.decoder = decoders.WordPiece()
    roles = dict(
        unk_token="[UNK]", pad_token="[PAD]", cls_token="[CLS]", sep_token="[SEP]", mask_token="[MASK]"
    )
    PreTrainedTokenizerFast(tokenizer_object=tok, model_max_length=512, **roles).save_pretrained(out_dir)
    return Path(out_dir)


def main(argv=None):
    parser = argparse.ArgumentParser(description="Write a tiny random-weight VLM directory (offline).")
    parser.add_argument("out_dir")
    builders = dict(
        smolvlm=build_tiny_smolvlm,
        florence2=build_tiny_florence2,
        smolvlm2=build_tiny_smolvlm2,
        siglip=build_tiny_siglip,
        wordpiece=build_wordpiece_tokenizer,
    )
    parser.add_argument(
        "--arch",
        choices=list(builders),
        default="smolvlm",
        help="smolvlm2: SmolVLA's backbone, no weights; siglip, wordpiece: SimVLA 2.0's tower, tokenizer",
    )
    args = parser.parse_args(argv)
    print(builders[args.arch](args.out_dir))


if __name__ == "__main__":
    main()
