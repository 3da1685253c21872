"""The tensor surgery of density control: add or remove Gaussians from the trained
parameters (``{name: nn.Parameter}``) and from the one Adam that optimises them, keeping
parameter, param group and Adam moments in step."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def _replace(params, optimizer, edit_param, edit_moment) -> None:
    """Swap each parameter for ``edit_param(name, data)`` and its Adam moments for
    ``edit_moment(moment)``."""
    for group in optimizer.param_groups:
        old = group["params"][0]
        name = group["name"]
        fresh = nn.Parameter(edit_param(name, old.data))
        state = optimizer.state.pop(old, None)
        if state:
            for key in ("exp_avg", "exp_avg_sq"):
                state[key] = edit_moment(state[key])
            optimizer.state[fresh] = state
        group["params"][0] = fresh
        params[name] = fresh


def append_rows(params, optimizer, rows: dict[str, Tensor]) -> None:
    """Append ``rows`` (``{name: [k, ...]}``) to every parameter; new Adam moments are 0."""
    k = next(iter(rows.values())).shape[0]
    _replace(params, optimizer, lambda name, p: torch.cat([p, rows[name]]),
             lambda m: torch.cat([m, m.new_zeros((k, *m.shape[1:]))]))


def keep_rows(params, optimizer, mask: Tensor) -> None:
    """Keep the Gaussians where ``mask [N]`` is true, with their Adam moments."""
    _replace(params, optimizer, lambda name, p: p[mask], lambda m: m[mask])
