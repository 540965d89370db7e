"""The Gaussian map: trainable parameters, non-trainable attributes and the Adam state, kept in step.

Every change of the set of Gaussians (add, clone, split, remove) goes through
`GaussianMap`, which rebuilds each parameter tensor and the matching rows of its
Adam moments (`exp_avg`, `exp_avg_sq`), and indexes the non-trainable attributes
(dynamic probability p_i, label l_i, creation keyframe k_i) the same way, so row r
of every tensor always describes the same Gaussian.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from dlrecon.io.gaussians import LAYOUT, TRAINABLE, write_gaussians

from .optim import Adam
from .projection import quat_to_rotmat

# name -> trailing shape, for the trainable parameters and the per-Gaussian attributes (the file layout,
# dlrecon.io.gaussians.LAYOUT, declares both)
PARAMS: dict[str, tuple[int, ...]] = {k: LAYOUT[k][0] for k in TRAINABLE}
ATTRS: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    k: (shape, {np.float32: torch.float32, np.int32: torch.int32}[dt]) for k, (shape, dt) in LAYOUT.items()
    if k not in TRAINABLE}
# How a split shrinks the scale of the children (3DGS).
SPLIT_SHRINK = 1.6


class GaussianMap:
    """The map: `params[name]` are leaf tensors optimised by one Adam; `attrs[name]` are plain tensors.

    lrs: learning rate per parameter name (PARAMS keys).
    """

    def __init__(self, lrs: dict[str, float], dtype: torch.dtype = torch.float32):
        missing = set(PARAMS) - set(lrs)
        if missing:
            raise ValueError(f"learning rates missing for {sorted(missing)}")
        self.dtype = dtype
        self.params: dict[str, Tensor] = {
            k: torch.zeros((0, *s), dtype=dtype, requires_grad=True) for k, s in PARAMS.items()
        }
        self.attrs: dict[str, Tensor] = {k: torch.zeros((0, *s), dtype=dt) for k, (s, dt) in ATTRS.items()}
        self.optimizer = Adam(
            [{"params": [self.params[k]], "lr": lrs[k], "name": k} for k in PARAMS], eps=1e-15
        )

    def __len__(self) -> int:
        return self.params["means"].shape[0]

    # ----- the one place that rebuilds tensors and optimizer state
    def _rebuild(self, index: Tensor | None, new: dict[str, Tensor] | None, new_state_from: Tensor | None = None) -> None:
        """Keep rows `index` (all when None), then append rows `new`.

        new_state_from: [M] rows of the *old* tensors whose Adam moments the appended rows inherit
        (clones); None gives the appended rows zero moments.
        """
        for group in self.optimizer.param_groups:
            name = group["name"]
            old = group["params"][0]
            parts = [old.detach() if index is None else old.detach()[index]]
            if new is not None:
                parts.append(new[name].to(self.dtype).reshape(-1, *PARAMS[name]))
            param = torch.cat(parts).requires_grad_(True)
            state = self.optimizer.state.pop(old, None)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    moment = state[key] if index is None else state[key][index]
                    if new is not None:
                        m = parts[1].shape[0]
                        extra = state[key][new_state_from] if new_state_from is not None else moment.new_zeros((m, *PARAMS[name]))
                        moment = torch.cat([moment, extra])
                    state[key] = moment
                self.optimizer.state[param] = state
            group["params"][0] = param
            self.params[name] = param
        for name, (shape, dt) in ATTRS.items():
            kept = self.attrs[name] if index is None else self.attrs[name][index]
            if new is not None:
                kept = torch.cat([kept, torch.as_tensor(new[name]).to(dt).reshape(-1, *shape)])
            self.attrs[name] = kept

    def _check_new(self, values: dict[str, Tensor]) -> int:
        need = set(PARAMS) | set(ATTRS)
        if set(values) != need:
            raise ValueError(f"add needs exactly {sorted(need)}, got {sorted(values)}")
        m = values["means"].shape[0]
        for k, v in values.items():
            shape = PARAMS[k] if k in PARAMS else ATTRS[k][0]
            if tuple(v.shape) != (m, *shape):
                raise ValueError(f"{k} must have shape {[m, *shape]}, got {list(v.shape)}")
        return m

    # ----- public edits
    def add(self, **values: Tensor) -> None:
        """Append M Gaussians: every PARAMS and ATTRS key, each [M, ...]; their Adam moments start at zero."""
        if self._check_new(values):
            self._rebuild(None, values)

    def remove(self, mask: Tensor) -> int:
        """Drop the Gaussians where mask [N] bool is True; returns how many."""
        mask = self._mask(mask, "remove")
        count = int(mask.sum())
        if count:
            self._rebuild(torch.nonzero(~mask).squeeze(1), None)
        return count

    def extract(self, mask: Tensor) -> dict[str, np.ndarray]:
        """Remove the Gaussians where mask [N] bool is True and return them in the npz layout (`arrays`)."""
        mask = self._mask(mask, "extract")
        keep = mask.numpy()
        rows = {k: v[keep] for k, v in self.arrays().items()}
        self.remove(mask)
        return rows

    def clone(self, mask: Tensor) -> int:
        """Duplicate the Gaussians where mask is True (the copies inherit the Adam moments)."""
        mask = self._mask(mask, "clone")
        rows = torch.nonzero(mask).squeeze(1)
        if rows.numel():
            self._rebuild(None, self._rows(rows), new_state_from=rows)
        return int(rows.numel())

    def split(self, mask: Tensor, n: int = 2, generator: torch.Generator | None = None) -> int:
        """Replace each selected Gaussian by n children sampled from it, scales / 1.6 (zero moments)."""
        mask = self._mask(mask, "split")
        rows = torch.nonzero(mask).squeeze(1)
        m = rows.numel()
        if not m:
            return 0
        src = self._rows(rows)
        rot = quat_to_rotmat(src["quats"])  # [M, 3, 3]
        scales = torch.exp(src["log_scales"])
        noise = torch.randn((n, m, 3), generator=generator, dtype=self.dtype) * scales
        means = (src["means"][None] + torch.einsum("mij,nmj->nmi", rot, noise)).reshape(-1, 3)
        children = {k: v.repeat(n, *([1] * (v.dim() - 1))) for k, v in src.items()}
        children["means"] = means
        children["log_scales"] = children["log_scales"] - math.log(SPLIT_SHRINK)
        keep = torch.nonzero(~mask).squeeze(1)
        self._rebuild(keep, children)
        return m

    def _mask(self, mask: Tensor, what: str) -> Tensor:
        mask = torch.as_tensor(mask, dtype=torch.bool)
        if tuple(mask.shape) != (len(self),):
            raise ValueError(f"{what}: mask must be [{len(self)}], got {list(mask.shape)}")
        return mask

    def _rows(self, rows: Tensor) -> dict[str, Tensor]:
        out = {k: v.detach()[rows].clone() for k, v in self.params.items()}
        out.update({k: v[rows].clone() for k, v in self.attrs.items()})
        return out

    # ----- derived quantities
    @property
    def opacities(self) -> Tensor:  # [N]
        return torch.sigmoid(self.params["opacity_logits"].detach())

    @property
    def scales(self) -> Tensor:  # [N, 3] metres
        return torch.exp(self.params["log_scales"].detach())

    def set_lr(self, name: str, lr: float) -> None:
        for group in self.optimizer.param_groups:
            if group["name"] == name:
                group["lr"] = lr

    # ----- files (docs/ARTIFACTS.md, map/gaussians.npz)
    def arrays(self) -> dict[str, np.ndarray]:
        """Every parameter and attribute as numpy, quaternions normalised, the npz layout."""
        out = {k: v.detach().cpu().numpy().astype(LAYOUT[k][1]) for k, v in self.params.items()}
        q = out["quats"]
        out["quats"] = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
        out.update({k: v.numpy().astype(LAYOUT[k][1]) for k, v in self.attrs.items()})
        return out

    def save(self, path: Path) -> None:
        write_gaussians(path, self.arrays(), compressed=True)

    @staticmethod
    def load(path: Path, lrs: dict[str, float]) -> "GaussianMap":
        data = np.load(path)
        gmap = GaussianMap(lrs)
        gmap.add(**{k: torch.from_numpy(np.asarray(data[k])) for k in LAYOUT})
        return gmap
