"""The relative loss of Landman & Haffert 2020, eq. (10)."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["relative_loss", "relative_loss_numpy"]


def relative_loss(
    pred: torch.Tensor, target: torch.Tensor, c_power: torch.Tensor, eps: float
) -> torch.Tensor:
    """``J = <(target - pred)^2> / (<c^2> + eps)``, ``<>`` over modes, then the batch mean.

    In ``cnn`` mode ``target = c``; in ``cnn+mvm`` mode ``target = c - R s`` and the numerator is
    the error of the full estimate ``R s + CNN(s)``, while the denominator stays the power of the
    true coefficients ``c`` (``c_power``), so that J is comparable between modes and with MVM
    alone."""
    err = torch.mean(torch.square(pred.float() - target.float()), dim=1)
    return torch.mean(err / (c_power.float() + eps))


def relative_loss_numpy(
    pred: np.ndarray, target: np.ndarray, c_power: np.ndarray, eps: float
) -> np.ndarray:
    """Per-sample J (float64), for evaluation."""
    err = np.mean(np.square(np.asarray(pred, np.float64) - target), axis=1)
    return err / (np.asarray(c_power, np.float64) + eps)
