"""Replay the head's velocity as one CUDA graph per Euler step (`--policy.cuda_graph=true`).

At batch 1 one velocity call is hundreds of small kernels (depth × ~15); on a GPU their launch cost, not
their arithmetic, sets the latency. Capturing the call once per input shape and replaying it launches them
all at once; the Euler loop around it is SimVLA's own (`SimVLA.sample_actions`; LeRobot's `euler_integrate`
under Real-Time Chunking). The captured function is the plain
path's, so the math is the same; the graph fixes memory addresses, so inputs are copied into static
buffers before each replay, and a graph is re-captured when the input shapes or the weights' storage
(e.g. after `.to(dtype)`) change.
"""

from collections.abc import Callable

import torch
from torch import nn
from torch.utils import _pytree as pytree

from .action_head import ObservationContext

pytree.register_dataclass(ObservationContext)  # so the per-chunk context flattens into its tensors
WARMUP_ITERS = 2  # eager runs on a side stream before capture (cuBLAS handles, SDPA kernel choice)


class CUDAGraphed:
    """`fn(*args)` → tensor, replayed from a CUDA graph; args are pytrees of CUDA tensors (None allowed)."""

    def __init__(self, fn: Callable[..., torch.Tensor], weights: nn.Module):
        self.fn, self.weights = fn, weights
        self._graphs: dict = {}

    def __call__(self, *args) -> torch.Tensor:
        leaves, spec = pytree.tree_flatten(args)
        autocast = torch.is_autocast_enabled("cuda")
        key = (
            spec,
            tuple((x.shape, x.dtype) for x in leaves),
            autocast,
            tuple(p.data_ptr() for p in self.weights.parameters()),
        )
        if key not in self._graphs:
            self._graphs = {
                key: self._capture(leaves, spec, autocast)
            }  # one live graph: its memory pool is freed
        static_in, static_out, graph = self._graphs[key]
        for dst, src in zip(static_in, leaves, strict=True):
            dst.copy_(src)
        graph.replay()
        return static_out.clone()

    def _capture(self, leaves, spec, autocast: bool):
        static_in = [x.clone() for x in leaves]
        args = pytree.tree_unflatten(static_in, spec)
        # Autocast's weight-cast cache must stay off inside a graph (its tensors are freed after capture).
        cast = torch.autocast(
            "cuda", dtype=torch.get_autocast_dtype("cuda"), enabled=autocast, cache_enabled=False
        )
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side), cast:
            for _ in range(WARMUP_ITERS):
                self.fn(*args)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph), cast:
            static_out = self.fn(*args)
        return static_in, static_out, graph
