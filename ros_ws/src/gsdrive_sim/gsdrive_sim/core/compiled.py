"""The simulator's functions under torch.compile: one guarded graph per function and process.

`compiled(fn)` is `fn` compiled the way the probe's rollout and the trainers' batched step
want it (`SimConfig.compile_probe`, `SimConfig.compile_step`): one full graph, dynamic
shapes (rows, agents, obstacles, map and route sizes), so every scenario and batch size
shares the graph of an agent mode and config. Scalar CPU kernels: the rows are few, and
torch 2.13's vectorised loop tails trip a false index-bounds check in the reactive agents'
gathers. Where compiling fails (no compiler, an unsupported op) the function runs eagerly
from then on, with one warning.

The caller passes fresh tensors (not views of a step's output, not inference tensors): the
graph's guards tell those apart, and fresh copies keep every call to one graph.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import torch
import torch.fx.experimental._config as fx_config

logger = logging.getLogger(__name__)

_COMPILED: dict[Callable[..., Any], Callable[..., Any]] = {}


def compiled(fn: Callable[..., Any]) -> Callable[..., Any]:
    """`fn` under torch.compile (made once per process and function; module docstring)."""
    if fn not in _COMPILED:
        graph = torch.compile(fn, dynamic=True, fullgraph=True, options={'cpp.simdlen': 1})

        def guarded(*args: object) -> Any:
            try:
                # No duck shaping: equal sizes (say 8 rows and an 8-step horizon) would
                # share one symbol, and one's specialisation would fix both. Config
                # floats become constants (the scenario's numbers are tensors): fewer
                # graph inputs, a cheaper call.
                with (
                    fx_config.patch(use_duck_shape=False),
                    torch._dynamo.config.patch(specialize_float=True),
                ):
                    return graph(*args)
            except Exception as e:  # noqa: BLE001 no compiler, an unsupported op ...
                logger.warning(
                    'compiling %s failed (%s: %s); it runs eagerly from now on',
                    fn.__qualname__,
                    type(e).__name__,
                    e,
                )
                _COMPILED[fn] = fn
                return fn(*args)

        _COMPILED[fn] = guarded
    return _COMPILED[fn]
