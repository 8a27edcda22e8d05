"""Simulator side of the `libero_pro` env type (imports LIBERO, so it is loaded only to build envs).

`create_libero_pro_envs` mirrors LeRobot 0.6.1's `create_libero_envs` but builds
`LiberoProGymEnv`, a subclass of LeRobot's LIBERO gym env; see `libero_pro.py` for why.
"""

from __future__ import annotations

from functools import partial

import gymnasium as gym
from lerobot.envs.libero import TASK_SUITE_MAX_STEPS, LiberoEnv, _select_task_ids
from lerobot.envs.utils import _LazyAsyncVectorEnv, parse_camera_names
from libero.libero import benchmark
from libero.libero.envs.bddl_utils import get_problem_info


def bddl_instruction(bddl_file: str) -> str:
    """The `(:language ...)` of a bddl file, parsed as LIBERO's own env does (`env.language_instruction`)."""
    return get_problem_info(bddl_file)["language_instruction"]


class LiberoProGymEnv(LiberoEnv):
    """LeRobot's LIBERO env for one LIBERO-PRO task: .npz init states, optionally the bddl instruction."""

    def __init__(
        self,
        task_suite,
        task_id: int,
        *,
        use_bddl_instruction: bool,
        init_states: bool = True,
        hard_reset: bool = True,
        **kwargs,
    ):
        # The parent would torch.load() a `.pruned_init` that LIBERO-PRO does not ship: build it without
        # init states (which also needs hard_reset=True there; the config already validated the pair).
        super().__init__(task_suite, task_id, init_states=False, hard_reset=True, **kwargs)
        self.init_states, self.hard_reset = init_states, hard_reset
        self._init_states = (
            task_suite.get_task_init_states(task_id) if init_states else None
        )  # reads the .npz
        if use_bddl_instruction:
            self.task_description = bddl_instruction(self._task_bddl_file)


def create_libero_pro_envs(cfg, n_envs: int, use_async_envs: bool = False):
    """`cfg`: a LiberoProEnvConfig. Returns {pro_suite_name: {task_id: vector env}}, the shape lerobot-eval
    expects (call `require_libero_pro` first)."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be a positive int; got {n_envs}")
    gym_kwargs = cfg.gym_kwargs
    task_ids = gym_kwargs.pop("task_ids", None)
    use_async = use_async_envs and n_envs > 1
    out: dict[str, dict[int, object]] = {}
    for base, suite_name in zip(cfg.base_suites, cfg.suites, strict=True):
        suite = benchmark.get_benchmark_dict()[suite_name]()
        make_one = partial(
            LiberoProGymEnv,
            suite,
            task_suite_name=suite_name,
            use_bddl_instruction=cfg.uses_bddl_instruction,
            camera_name=parse_camera_names(cfg.camera_name),
            init_states=cfg.init_states,
            episode_length=cfg.episode_length or TASK_SUITE_MAX_STEPS[base],
            n_envs=n_envs,
            control_mode=cfg.control_mode,
            camera_name_mapping=cfg.camera_name_mapping,
            **gym_kwargs,
        )
        out[suite_name] = {}
        for task_id in _select_task_ids(len(suite.tasks), task_ids):
            fns = [partial(make_one, task_id, episode_index=i) for i in range(n_envs)]
            if use_async:
                out[suite_name][task_id] = _LazyAsyncVectorEnv(fns)
            else:
                out[suite_name][task_id] = gym.vector.SyncVectorEnv(
                    fns, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP
                )
    return out
