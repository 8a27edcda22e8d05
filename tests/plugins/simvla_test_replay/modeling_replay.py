import json

import torch
from lerobot.policies.pretrained import PreTrainedPolicy

from .configuration_replay import ReplayConfig


class ReplayPolicy(PreTrainedPolicy):
    config_class = ReplayConfig
    name = "simvla_test_replay"

    def __init__(self, config: ReplayConfig, actions: torch.Tensor | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        action_dim = config.output_features["action"].shape[0]
        if actions is not None and tuple(actions.shape) != (config.n_steps, action_dim):
            raise ValueError(
                f"actions must have shape {(config.n_steps, action_dim)}, got {tuple(actions.shape)}"
            )
        self.register_buffer(
            "actions", torch.zeros(config.n_steps, action_dim) if actions is None else actions.float()
        )
        self._step = 0

    def reset(self):
        self._step = 0

    def get_optim_params(self):
        return self.parameters()

    def forward(self, batch):
        raise NotImplementedError("the replay policy is for evaluation only")

    @torch.no_grad()
    def predict_action_chunk(self, batch, **kwargs):
        return self.select_action(batch)[:, None]

    @torch.no_grad()
    def select_action(self, batch, **kwargs):
        if self.config.task_log:
            with open(self.config.task_log, "a", encoding="utf-8") as log:
                log.write(json.dumps({"step": self._step, "task": list(batch.get("task", []))}) + "\n")
        batch_size = batch["observation.state"].shape[0]
        row = self.actions[min(self._step, len(self.actions) - 1)]  # hold the last action past the end
        self._step += 1
        return row.expand(batch_size, -1).clone()
