"""What a loop hands the plane logger, checked: one line naming the problem and the fix."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

HEALTH_TOLERANCE = 1e-4
"""Largest |d| at a roll-out's first step (theta = theta_old) that float rounding explains;
past it something in the policy differs between acting and the loss (dropout, batch norm,
a stochastic layer), and the view says so."""


class PlaneLogError(ValueError):
    """Bad input to the plane logger; the message is one line naming the problem and the fix."""


def check_finite(name: str, values: torch.Tensor) -> None:
    # In numpy: a minibatch's check is a microsecond there, tens in torch's op dispatch.
    bad = ~np.isfinite(values.detach().numpy())
    if bool(bad.any()):
        raise PlaneLogError(
            f"{name} holds {int(bad.sum())} NaN or infinite value(s) of {values.numel()}: "
            "the plane records finite numbers only (check the loss and the roll-out)"
        )


def as_vector(name: str, values: Any, count: int | None = None, *, grad_ok: bool = False) -> torch.Tensor:
    """A detached float32 ``[N]`` CPU copy, with the problems a caller can make said in one line."""
    if isinstance(values, torch.Tensor):
        if values.requires_grad and not grad_ok:
            raise PlaneLogError(
                f"{name} still requires grad: pi_old's values are constants; pass {name}.detach() "
                "(or compute it under torch.no_grad())"
            )
        tensor = values.detach().to("cpu")
    else:
        tensor = torch.as_tensor(np.asarray(values))
    tensor = tensor.reshape(-1) if tensor.dim() > 1 and tensor.shape[-1] == 1 else tensor
    if tensor.dim() != 1:
        raise PlaneLogError(f"{name} must be one value per sample, got shape {tuple(tensor.shape)}")
    if count is not None and tensor.shape[0] != count:
        raise PlaneLogError(f"{name} has {tensor.shape[0]} values, expected {count} (one per sample of this call)")
    tensor = tensor.to(torch.float32)
    check_finite(name, tensor)
    return tensor


def as_indices(values: Any, count: int) -> np.ndarray:
    """``[B]`` int64 sample indices of a roll-out of ``count`` samples."""
    picked = np.asarray(values.detach().cpu() if isinstance(values, torch.Tensor) else values)
    picked = picked.reshape(-1).astype(np.int64, copy=False)
    size = int(picked.shape[0])
    if size == 0 or int(picked.min()) < 0 or int(picked.max()) >= count:
        got = "none" if size == 0 else f"{int(picked.min())}..{int(picked.max())}"
        raise PlaneLogError(
            f"indices must pick samples 0..{count - 1} of this roll-out, got {got} "
            f"(the roll-out told to rollout() has {count})"
        )
    return picked


def per_sample_facts(name: str, values: Any, count: int, default: np.ndarray) -> np.ndarray:
    """A roll-out's per-sample fact (env, step, episode), or ``default`` where the loop gives none."""
    if values is None:
        return default
    array = np.asarray(values).reshape(-1)
    if array.shape[0] != count:
        raise PlaneLogError(f"{name} has {array.shape[0]} values, expected {count} (one per roll-out sample)")
    return array.astype(default.dtype)


def ratio_band_count(log_ratio: torch.Tensor, clip_range: float) -> int:
    """Samples outside PPO's band ``|r - 1| > eps``, with r = exp(d) in float32 exactly as SB3's
    ``clip_fraction`` and CleanRL's ``clipfracs`` compute it: whatever the sign of A, so it
    also counts Q2 and Q4 points that PPO's min() does not clip (tests/test_sb3.py and
    tests/test_cleanrl.py compare it with the libraries' own)."""
    return int((torch.abs(torch.exp(log_ratio.float()) - 1) > clip_range).sum())
