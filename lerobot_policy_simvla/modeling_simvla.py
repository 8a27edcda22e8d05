"""SimVLA policy: encode the observation once with the VLM, denoise an action chunk in the head (paper §3).

Inputs arrive from the processor pipeline already normalised (state, action) and batched; images are
float [0, 1] at any size and are resized / normalised here so train and eval share one code path.
Instructions are tokenised here too, with the tokenizer stored inside the checkpoint (vlm/), so a saved
policy rebuilds without downloading the base VLM.
"""

import contextlib
import json
import logging
from collections import deque
from pathlib import Path

import torch
import torch.nn.functional as F
from huggingface_hub import snapshot_download
from lerobot.configs import FeatureType
from lerobot.policies.pretrained import PreTrainedPolicy
from safetensors import SafetensorError
from safetensors.torch import load_model
from torch import Tensor

from . import flow_matching as fm
from .action_head import ActionHead, Context
from .configuration_simvla import SimVLAConfig
from .cuda_graph import CUDAGraphed
from .keys import load_layout, split
from .vlm import load_backbone, load_tokenizer

VLM_SUBDIR = "vlm"  # VLM config + tokenizer inside every checkpoint
logger = logging.getLogger(__name__)


class SimVLAPolicy(PreTrainedPolicy):
    config_class = SimVLAConfig
    name = "simvla"

    def __init__(self, config: SimVLAConfig, vlm_dir: str | Path | None = None, dataset_meta=None, **kwargs):
        """`vlm_dir`: a checkpoint's vlm/ folder; the architecture comes from there and the weights from
        the checkpoint, so nothing is downloaded. Without it, `config.vlm_model_name` is loaded.
        `dataset_meta` (passed by lerobot-train): a merged dataset's key layout is recorded in the config."""
        super().__init__(config)
        layout = load_layout(dataset_meta.root) if dataset_meta is not None and config.action_layout is None else None
        if layout is not None:
            config.action_layout = [list(kd) for kd in layout["action"]]
        config.validate_features()
        source = vlm_dir or config.vlm_model_name
        self.vlm, self.vlm_config = load_backbone(source, load_weights=config.load_vlm_weights and vlm_dir is None)
        self.tokenizer = load_tokenizer(source)
        self.vlm.check_image_size(config.image_size)
        self.head = ActionHead(
            action_dim=config.action_dim, state_dim=config.state_dim, context_dim=self.vlm.hidden_size,
            chunk_size=config.chunk_size, hidden_size=config.hidden_size, depth=config.depth,
            num_heads=config.num_heads, mlp_ratio=config.head_mlp_ratio, dropout=config.head_dropout,
            time_dim=config.head_time_dim, max_len=config.head_max_len, conditioning=config.conditioning,
            context_attends_actions=config.context_attends_actions)
        self.register_buffer("image_mean", torch.tensor(config.image_mean).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(config.image_std).view(1, 1, 3, 1, 1), persistent=False)
        # Training forward passes so far: saved with the weights, it drives vlm_freeze_steps and makes the
        # training noise a function of (train_seed, step, rank), so a resumed run continues the same trajectory.
        self.register_buffer("train_steps", torch.zeros((), dtype=torch.long))
        if config.freeze_vlm:
            self.vlm.requires_grad_(False)
        if config.gradient_checkpointing:
            self.vlm.enable_gradient_checkpointing()
            self.head.gradient_checkpointing = True
        self._velocity = torch.compile(self.head.velocity) if config.compile_head else self.head.velocity
        self._graphed_denoise = CUDAGraphed(self._denoise, self.head) if config.cuda_graph else None
        self._token_cache: dict[str, tuple[list[int], list[int]]] = {}
        self.reset()

    # --- LeRobot API ---------------------------------------------------------------------------------
    def reset(self):
        """Called at every episode start: drop queued actions, re-seed the inference noise if seeded."""
        self._action_queue = deque(maxlen=self.config.n_action_steps)
        self._noise_generator = None  # created on first use, on the input's device

    def get_optim_params(self) -> list[dict]:
        """Two groups: the VLM at lr × vlm_lr_multiplier (T6), everything else at lr."""
        vlm = [p for p in self.vlm.parameters() if p.requires_grad]
        head = [p for n, p in self.named_parameters() if not n.startswith("vlm.") and p.requires_grad]
        groups = [{"params": head}]
        if vlm:
            groups.append({"params": vlm, "lr": self.config.optimizer_lr * self.config.vlm_lr_multiplier})
        return groups

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Flow-matching loss: x_t = t·ε + (1 − t)·x, regress ε − x, masked by action_is_pad."""
        if not self.training:
            return self._loss(batch, reduction)
        self._apply_freeze_schedule()
        with self._step_rng():
            out = self._loss(batch, reduction)
        self.train_steps += 1
        return out

    def _loss(self, batch: dict[str, Tensor], reduction: str) -> tuple[Tensor, dict]:
        actions = batch["action"]
        expected = (self.config.chunk_size, self.config.action_dim)
        if actions.dim() != 3 or tuple(actions.shape[1:]) != expected:
            raise ValueError(f"batch['action'] has shape {tuple(actions.shape)}, expected (B, {expected[0]}, "
                             f"{expected[1]}) = (batch, chunk_size, action dim of the checkpoint's features)")
        self._check_finite("action", actions)
        ctx = self._encode(batch)
        noise = torch.randn_like(actions)
        t = fm.sample_time(actions.shape[0], alpha=self.config.time_beta_alpha, t_min=self.config.time_min,
                           device=actions.device)
        v = self.head.velocity(ctx, fm.interpolate(actions, noise, t), t)
        loss = fm.masked_mse(v, fm.target_velocity(actions, noise), batch.get("action_is_pad"), reduction)
        return loss, ({"loss": loss.item()} if reduction == "mean" else {})

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions: the VLM runs once, then Euler steps in the head."""
        device = batch[self.config.state_key].device
        if self._graphed_denoise is not None and device.type != "cuda":
            raise ValueError(f"cuda_graph=True needs the policy on a CUDA device, but the inputs are on {device}: "
                             "set --policy.device=cuda or leave --policy.cuda_graph off")
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.config.inference_autocast_bf16):
            ctx = self._encode(batch)
            b = ctx.state.shape[0]
            if noise is None:
                noise = torch.randn(b, self.config.chunk_size, self.config.action_dim, device=device,
                                    generator=self._noise_source(device))
            actions = (self._graphed_denoise or self._denoise)(ctx, noise.float())
        return actions.float()

    def _denoise(self, ctx: Context, noise: Tensor) -> Tensor:
        """Everything after the VLM: the Euler loop over the head (what cuda_graph captures)."""
        return fm.euler_integrate(lambda x, t: self._velocity(ctx, x, t), noise, self.config.num_inference_steps)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """Receding horizon: predict a chunk, execute its first n_action_steps, then re-plan."""
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    @contextlib.contextmanager
    def _step_rng(self):
        """Fork the global RNG and seed it from (train_seed, step, rank): noise, t and dropout of step k are
        then the same whether or not the run was interrupted and resumed (LeRobot's resume does not
        restore the RNG stream exactly). train_seed=None keeps the global RNG."""
        if self.config.train_seed is None:
            yield
            return
        rank = torch.distributed.get_rank() if torch.distributed.is_initialized() else 0
        device = self.train_steps.device
        with torch.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else []):
            torch.manual_seed(hash((self.config.train_seed, int(self.train_steps), rank)) % 2**63)
            yield

    def _noise_source(self, device) -> torch.Generator | None:
        """None = the global torch RNG (seeded by lerobot's --seed); noise_seed gives each episode the same noise."""
        if self.config.noise_seed is not None and self._noise_generator is None:
            self._noise_generator = torch.Generator(device=device).manual_seed(self.config.noise_seed)
        return self._noise_generator

    def split_action(self, action: Tensor) -> dict[str, Tensor]:
        """(…, action_dim) → {dataset action key: (…, dim)} for a policy trained on a merged dataset."""
        return split(action, self.config.action_layout or [("action", self.config.action_dim)])

    # --- observation → context -----------------------------------------------------------------------
    def _encode(self, batch: dict[str, Tensor]):
        if self.config.state_key not in batch:
            raise KeyError(f"batch has no {self.config.state_key!r}; keys: {sorted(batch)}")
        state = batch[self.config.state_key]
        if state.dim() != 2 or state.shape[1] != self.config.state_dim:
            raise ValueError(f"{self.config.state_key} has shape {tuple(state.shape)}, expected (B, "
                             f"{self.config.state_dim}) as in the checkpoint's input features")
        self._check_finite(self.config.state_key, state)
        images = self._prepare_images(batch, state.shape[0])
        input_ids, text_mask = self._tokenize(batch.get("task"), state.shape[0], state.device)
        image_mask = torch.ones(images.shape[:2], dtype=torch.bool, device=images.device)
        mask = text_mask if self.config.mask_padding else None
        vlm_frozen = self.config.freeze_vlm or self.train_steps < self.config.vlm_freeze_steps
        with torch.set_grad_enabled(torch.is_grad_enabled() and not vlm_frozen):
            z, z_mask = self.vlm.encode(images, image_mask, input_ids, mask)
        return self.head.encode_context(z, z_mask, state)

    def _prepare_images(self, batch, batch_size: int) -> Tensor:
        known = {k for k, ft in self.config.input_features.items() if ft.type is FeatureType.VISUAL}
        unknown = sorted(k for k in batch if k.startswith("observation.image") and not k.endswith("_is_pad")
                         and k not in known)
        if unknown:
            raise KeyError(f"unknown camera(s) {unknown}: this policy was trained with {sorted(known)}. Map names "
                           "with --rename_map='{\"<env key>\": \"<policy key>\"}' or drop the extra camera")
        views = []
        for cam in self.config.cameras:
            if cam not in batch:
                present = sorted(k for k in batch if k.startswith("observation.image"))
                raise KeyError(f"camera {cam!r} expected by the policy is missing from the observation (cameras "
                               f"present: {present}). Map names with --rename_map='{{\"<env key>\": \"{cam}\"}}'")
            img = batch[cam]
            if img.dim() != 4 or img.shape[1] != 3 or not img.is_floating_point():
                raise ValueError(f"{cam} must be a float (B, 3, H, W) image in [0, 1], got {tuple(img.shape)} "
                                 f"{img.dtype}")
            if img.shape[0] != batch_size:
                raise ValueError(f"{cam} has batch size {img.shape[0]}, state has {batch_size}")
            self._check_finite(cam, img)
            size = self.config.image_size
            if img.shape[-2:] != (size, size):
                img = F.interpolate(img.float(), size=(size, size), mode=self.config.resize_interpolation,
                                    antialias=True, align_corners=False)
            views.append(img)
        images = torch.stack(views, dim=1)
        return (images - self.image_mean) / self.image_std

    def _tokenize(self, tasks, batch_size: int, device) -> tuple[Tensor, Tensor]:
        if tasks is None:
            raise KeyError("batch has no 'task' (the instruction); LeRobot datasets and envs provide it")
        if isinstance(tasks, str):
            tasks = [tasks] * batch_size
        if len(tasks) != batch_size:
            raise ValueError(f"got {len(tasks)} task strings for a batch of {batch_size}")
        ids, masks = zip(*(self._tokenize_one(t) for t in tasks), strict=True)
        return torch.tensor(ids, device=device), torch.tensor(masks, device=device, dtype=torch.bool)

    def _tokenize_one(self, task: str) -> tuple[list[int], list[int]]:
        """Tokenised once per distinct instruction (cached); truncation is logged once per instruction."""
        if task not in self._token_cache:
            text = task if self.config.task_segment is None else task.split("@")[self.config.task_segment]
            if not text.strip() and self.config.default_task:
                text = self.config.default_task
            if not text.strip():
                raise ValueError(f"empty instruction (task={task!r}); SimVLA is language-conditioned: give the "
                                 "dataset/env an instruction or set --policy.default_task")
            n = self.config.tokenizer_max_length
            full = self.tokenizer(text)["input_ids"]
            if len(full) > n:
                logger.warning("instruction %r is %d tokens, truncated to tokenizer_max_length=%d", text, len(full), n)
            enc = self.tokenizer(text, padding="max_length", truncation=True, max_length=n)
            self._token_cache[task] = (enc["input_ids"], enc["attention_mask"])
        return self._token_cache[task]

    @staticmethod
    def _check_finite(name: str, x: Tensor) -> None:
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf; check the sensor data / dataset frames")

    def _apply_freeze_schedule(self):
        """Upstream warm-up (vlm_freeze_steps): only the action encoder/decoder train for the first N steps."""
        if self.config.vlm_freeze_steps <= 0:
            return
        frozen = bool(self.train_steps < self.config.vlm_freeze_steps)
        for name, p in self.named_parameters():
            trainable_always = name.startswith(("head.action_encoder.", "head.action_decoder."))
            p.requires_grad_(trainable_always or (not frozen and not (self.config.freeze_vlm and name.startswith("vlm."))))

    # --- save / load -----------------------------------------------------------------------------------
    def _save_pretrained(self, save_directory: Path, state_dict=None) -> None:
        super()._save_pretrained(save_directory, state_dict=state_dict)
        vlm_dir = Path(save_directory) / VLM_SUBDIR
        self.vlm_config.save_pretrained(vlm_dir)
        self.tokenizer.save_pretrained(vlm_dir, legacy_format=False)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """LeRobot's card plus what a SimVLA user needs: backbone, head, chunking, how to evaluate."""
        card = super().generate_model_card(dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta)
        c = self.config
        head_params = sum(p.numel() for p in self.head.parameters())
        repo = c.repo_id or "<this repo>"
        card.text += f"""
## SimVLA

[SimVLA](https://arxiv.org/abs/2602.18224) via [lerobot_policy_simvla](https://pypi.org/project/lerobot_policy_simvla/)
(`pip install lerobot_policy_simvla`).

| | |
|---|---|
| VLM backbone | `{c.vlm_model_name}` ({self.vlm_config.model_type}), images {c.image_size} px, cameras {c.cameras} |
| action head | {c.conditioning}, hidden {c.hidden_size}, depth {c.depth}, heads {c.num_heads} ({head_params / 1e6:.1f} M params) |
| chunking | H = {c.chunk_size}, {c.n_action_steps} actions executed per plan, {c.num_inference_steps} Euler steps |
| normalization | {dict((k, v.value) for k, v in c.normalization_mapping.items())} (stats inside the processors) |
| training data | `{dataset_repo_id}` |

Evaluate: `lerobot-eval --policy.path={repo} --env.type=libero --env.task=libero_spatial --eval.n_episodes=50`
(LIBERO example; use the env this policy was trained for).
Fine-tune: `lerobot-train --policy.path={repo} --dataset.repo_id=<dataset> --policy.push_to_hub=false`.
"""
        return card

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: SimVLAConfig | None = None, strict: bool = True,
                        revision: str | None = None, cache_dir=None, force_download: bool = False,
                        local_files_only: bool = False, token=None, **kwargs) -> "SimVLAPolicy":
        """Load a checkpoint dir or hub repo. Unlike LeRobot's default (strict=False, warnings), missing,
        unexpected or mis-shaped weights raise; pass strict=False to load partially on purpose."""
        path = resolve_checkpoint_dir(pretrained_name_or_path, revision=revision, cache_dir=cache_dir,
                                      force_download=force_download, local_files_only=local_files_only, token=token)
        if config is None:
            config = load_config(path)
        if not (path / VLM_SUBDIR).is_dir():
            raise FileNotFoundError(f"{path} has no {VLM_SUBDIR}/ folder (VLM config + tokenizer): not a "
                                    "lerobot_policy_simvla checkpoint, or an incomplete download")
        policy = cls(config, vlm_dir=path / VLM_SUBDIR)
        load_weights(policy, path / "model.safetensors", strict=strict)
        policy.to(config.device)
        policy.eval()
        return policy


def resolve_checkpoint_dir(name_or_path, **hub_kwargs) -> Path:
    """A local directory as is; a hub id through huggingface_hub's cache (honours HF_HUB_OFFLINE)."""
    path = Path(name_or_path)
    if path.is_dir():
        return path
    return Path(snapshot_download(str(name_or_path), allow_patterns=["*.json", "*.safetensors", "*.md"], **hub_kwargs))


def load_config(path: Path) -> SimVLAConfig:
    """Read config.json, refusing other policy types with a clear message before draccus sees it."""
    config_file = path / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"{config_file} not found: not a LeRobot policy checkpoint")
    kind = json.loads(config_file.read_text()).get("type")
    if kind != "simvla":
        raise ValueError(f"{path} holds a policy of type {kind!r}, not 'simvla'; load it with that policy's class")
    return SimVLAConfig.from_pretrained(path)


def load_weights(policy: torch.nn.Module, file: Path, strict: bool = True) -> None:
    """Load model.safetensors, turning every way it can fail into an error that names the problem."""
    if not file.is_file():
        raise FileNotFoundError(f"weights file {file} not found")
    try:
        missing, unexpected = load_model(policy, str(file), strict=False, device="cpu")
    except SafetensorError as e:
        raise ValueError(f"{file} is truncated or corrupt ({e}); re-download or re-save the checkpoint") from e
    except RuntimeError as e:  # size mismatches
        raise ValueError(f"weights in {file} do not fit this model's shapes: {e}") from e
    check_keys(missing, unexpected, str(file), strict)


def check_keys(missing, unexpected, source: str, strict: bool = True) -> None:
    if missing or unexpected:
        msg = (f"{source}: {len(missing)} missing keys {sorted(missing)[:10]}, {len(unexpected)} unexpected keys "
               f"{sorted(unexpected)[:10]}")
        if strict:
            raise ValueError(msg + " — the checkpoint does not match this config (pass strict=False to load anyway)")
        logger.warning(msg)
