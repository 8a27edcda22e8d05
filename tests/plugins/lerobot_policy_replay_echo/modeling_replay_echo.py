from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from lerobot.policies.pretrained import PreTrainedPolicy

from .configuration_replay_echo import ReplayEchoConfig


def _stack(column) -> np.ndarray:
    return np.stack([np.atleast_1d(np.asarray(v, dtype=np.float32)) for v in column.to_pylist()])


class ReplayEchoPolicy(PreTrainedPolicy):
    config_class = ReplayEchoConfig
    name = "replay_echo"

    def __init__(self, config: ReplayEchoConfig, **kwargs):
        super().__init__(config)
        self.config = config
        self.anchor = torch.nn.Parameter(torch.zeros(1))  # save/load needs a non-empty state dict
        self.states = self.actions = None
        if config.mode == "recorded":
            tables = [
                pq.read_table(p, columns=["observation.state", "action"])
                for p in sorted(Path(config.dataset_root, "data").rglob("*.parquet"))
            ]
            self.states = torch.from_numpy(
                np.concatenate([_stack(t.column("observation.state")) for t in tables])
            )
            self.actions = torch.from_numpy(np.concatenate([_stack(t.column("action")) for t in tables]))

    def get_optim_params(self):
        return self.parameters()

    def reset(self):
        pass

    def forward(self, batch):
        raise NotImplementedError("replay_echo is for evaluation only")

    def predict_action_chunk(self, batch, **kwargs):
        return self.select_action(batch).unsqueeze(1)

    def select_action(self, batch, **kwargs):
        missing = [k for k in self.config.input_features if k not in batch]
        if missing:
            raise KeyError(f"replay_echo: the env did not provide {missing}; it gave {sorted(batch)}")
        state = batch["observation.state"].float().cpu()
        action_dim = self.config.output_features["action"].shape[0]
        if self.config.mode == "zeros":
            return torch.zeros(state.shape[0], action_dim)
        dist, idx = (state[:, None, :] - self.states[None]).abs().amax(dim=-1).min(dim=1)
        if dist.max() > 1e-5:
            raise RuntimeError(
                f"replay_echo: served state is not a dataset frame (distance {dist.max():.3g})"
            )
        return self.actions[idx]
