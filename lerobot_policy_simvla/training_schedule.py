"""What a training forward pass does around the loss, besides the math.

- the precision's autocast (`dtype`, T7; precision.py);
- the authors' VLM freeze window (`vlm_freeze_steps`): only the action encoder and decoder train for the first
  N passes;
- a per-step seed: the noise, flow time and dropout of pass k depend on (seed, k, rank) alone, so an
  interrupted and resumed run continues on the same trajectory (LeRobot's resume does not restore the RNG
  stream exactly). The seed is `train_seed`, or with train_seed=None the seed torch was given when the
  policy was built: lerobot-train seeds torch with --seed before it builds the policy, and a resume again
  with the run's own seed (its train_config.json), so --seed=1 and --seed=2 draw different noise;
- one warning when the optimizer lacks the VLM's LR group (T6).

The count of training forward passes drives them. The policy saves it with its weights (its
`training_forward_passes` buffer); the schedule keeps its value on the host too, read from the tensor once
after building or loading and then counted beside it, so a step reads nothing back from the device.
"""

import contextlib
import logging

import torch

from .precision import TrainingPrecision

logger = logging.getLogger(__name__)
ENCODER_DECODER = ("head.action_encoder.", "head.action_decoder.")  # what trains inside the freeze window


class TrainingSchedule:
    """The schedule of `policy` (its config, its `model`, its `training_forward_passes` buffer)."""

    def __init__(self, policy):
        self.policy, self.config = policy, policy.config
        self.precision = TrainingPrecision(policy.config)
        # The training stream's seed, read once now (see above); None keeps the global RNG, for a caller that
        # seeds it itself before each pass (tests/fsdp2_probe.py's single-process replay of two ranks).
        seed = policy.config.train_seed
        self.seed: int | None = torch.initial_seed() if seed is None else seed
        self.optimizer_has_vlm_group = False  # set by the policy's get_optim_params
        self._host_count: int | None = None
        self._trains_outside_freeze: set[str] | None = None  # what trains, recorded at the first step
        self._warned_vlm_lr = False

    def forward_passes(self) -> int:
        if self._host_count is None:
            self._host_count = int(self.policy.training_forward_passes)
        return self._host_count

    def reload(self) -> None:
        """The count's tensor was loaded (a checkpoint, a resume): read it again at the next step."""
        self._host_count = None

    @contextlib.contextmanager
    def step(self, device: torch.device):
        """One training forward pass: the freeze window applied, then the loss seeded and under the
        precision's autocast; counted when it ends."""
        self._warn_once_if_the_vlm_lr_group_is_missing()
        self._apply_freeze_window()
        with self.precision.autocast(device), self._seeded():
            yield
        self.policy.training_forward_passes += 1
        self._host_count = self.forward_passes() + 1

    @contextlib.contextmanager
    def _seeded(self):
        """Fork the global RNG and seed it from (seed, count, rank); seed=None keeps the global RNG."""
        if self.seed is None:
            yield
            return
        rank = torch.distributed.get_rank() if torch.distributed.is_initialized() else 0
        device = self.policy.training_forward_passes.device
        with torch.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else []):
            torch.manual_seed(hash((self.seed, self.forward_passes(), rank)) % 2**63)
            yield

    def _apply_freeze_window(self):
        """It pauses what trains when training starts and restores exactly that set, so freezing done
        elsewhere (freeze_vlm, PEFT's frozen base weights) is never undone."""
        window = self.config.vlm_freeze_steps
        if window <= 0:
            return
        model = self.policy.model
        if self._trains_outside_freeze is None:
            self._trains_outside_freeze = {n for n, p in model.named_parameters() if p.requires_grad}
            if self.forward_passes() >= window:
                # LeRobot loads a resumed run and a fine-tune's --policy.path the same way: the count
                # must continue for --resume to be exact, so a fine-tune starts past its window.
                logger.warning(
                    "the vlm_freeze_steps=%d window is already over: this checkpoint has trained %d forward "
                    "passes, and the count continues over the checkpoint's life (so --resume is exact). To "
                    "freeze again when fine-tuning from it, set --policy.vlm_freeze_steps=%d",
                    window,
                    self.forward_passes(),
                    self.forward_passes() + window,
                )
        in_window = self.forward_passes() < window
        for name, p in model.named_parameters():
            trains = name.startswith(ENCODER_DECODER) or not in_window
            p.requires_grad_(name in self._trains_outside_freeze and trains)

    def _warn_once_if_the_vlm_lr_group_is_missing(self):
        c = self.config
        if self.optimizer_has_vlm_group or self._warned_vlm_lr or c.vlm_lr_multiplier == 1.0 or c.freeze_vlm:
            return
        logger.warning(
            "the optimizer was not built from policy.get_optim_params() (lerobot-train does that only with "
            "--use_policy_training_preset=true), so the VLM trains at the full learning rate, not at "
            "vlm_lr_multiplier=%s × lr (T6: 1.0 collapses LIBERO to 44 %%)",
            c.vlm_lr_multiplier,
        )
        self._warned_vlm_lr = True
