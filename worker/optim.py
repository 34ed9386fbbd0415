"""Adam with named parameter groups, exponential learning-rate schedules (Octree-GS defaults),
and row-wise growing / pruning of anchor parameters together with their Adam moments."""

from __future__ import annotations

import torch
from torch import nn

# name -> (start lr, end lr); end None = constant
LR = {
    "anchor_feat": (0.0075, None),
    "scaling": (0.007, None),
    "offsets": (0.01, 1e-4),
    "mlp_opacity": (0.002, 2e-5),
    "mlp_cov": (0.004, 4e-5),
    "mlp_color": (0.008, 5e-5),
    "appearance": (0.002, 2e-4),
}


def make_optimizer(model, appearance) -> torch.optim.Adam:
    groups = [{"name": n, "params": [getattr(model, n)], "lr": LR[n][0]} for n in model.anchor_params()]
    for n in ("mlp_opacity", "mlp_cov", "mlp_color"):
        groups.append({"name": n, "params": list(getattr(model, n).parameters()), "lr": LR[n][0]})
    if appearance is not None:
        groups.append({"name": "appearance", "params": list(appearance.parameters()), "lr": LR["appearance"][0]})
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15)


def set_lr(opt, it: int, total: int):
    f = min(1.0, it / max(1, total))
    for g in opt.param_groups:
        a, b = LR[g["name"]]
        g["lr"] = a if b is None else a * (b / a) ** f


def _group(opt, name):
    return next(g for g in opt.param_groups if g["name"] == name)


def replace_rows(opt, model, keep: torch.Tensor | None, new_rows: dict | None):
    """Keep rows `keep` (bool mask) of every anchor parameter, then append `new_rows[name]`,
    carrying the Adam moments along (new rows start with zero moments)."""
    for name in model.anchor_params():
        old = getattr(model, name)
        g = _group(opt, name)
        st = opt.state.pop(old, None)
        data = old.data if keep is None else old.data[keep]
        if new_rows is not None:
            data = torch.cat([data, new_rows[name].to(data)])
        p = nn.Parameter(data.contiguous())
        if st is not None:
            for k in ("exp_avg", "exp_avg_sq"):
                v = st[k] if keep is None else st[k][keep]
                if new_rows is not None:
                    v = torch.cat([v, torch.zeros_like(new_rows[name]).to(v)])
                st[k] = v.contiguous()
            opt.state[p] = st
        g["params"] = [p]
        setattr(model, name, p)
