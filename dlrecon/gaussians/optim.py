"""Adam for the Gaussian map: the update of `torch.optim.Adam` (no weight decay, no AMSGrad), in the
same order of operations, with the same `param_groups` / `state` layout that `GaussianMap` edits.

Why not torch.optim: its first call imports torch._dynamo (3.6-7 s on a 2-core laptop CPU, once per
process: 36-72 ms per input frame of a 100-frame map stage); nothing else in dlrecon needs it.
tests/test_map_units.py holds the two equal, step for step.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


class Adam:
    """param_groups: [{"params": [Tensor], "lr": float, ...}] (extra keys, e.g. "name", are kept);
    state[param] = {"step": float, "exp_avg": Tensor, "exp_avg_sq": Tensor} once param has taken a step."""

    def __init__(self, groups: list[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if not 0.0 <= betas[0] < 1.0 or not 0.0 <= betas[1] < 1.0:
            raise ValueError(f"Adam betas must lie in [0, 1), got {betas}")
        if eps < 0:
            raise ValueError(f"Adam eps must be >= 0, got {eps}")
        self.param_groups = [dict(g, params=list(g["params"])) for g in groups]
        for g in self.param_groups:
            if g.get("lr", -1) < 0:
                raise ValueError(f"every Adam group needs a learning rate >= 0, got {g.get('lr')}")
        self.betas, self.eps = betas, eps
        self.state: dict[Tensor, dict] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for g in self.param_groups:
            for p in g["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for g in self.param_groups:
            for p in g["params"]:
                if p.grad is None:
                    continue
                st = self.state.get(p)
                if not st:
                    st = self.state[p] = {"step": 0.0, "exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}
                st["step"] += 1
                grad, m, v = p.grad, st["exp_avg"], st["exp_avg_sq"]
                m.lerp_(grad, 1 - beta1)
                v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                step_size = g["lr"] / (1 - beta1 ** st["step"])
                denom = (v.sqrt() / math.sqrt(1 - beta2 ** st["step"])).add_(self.eps)
                p.addcdiv_(m, denom, value=-step_size)
