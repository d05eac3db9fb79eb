"""Typed outputs of the CTT predictor."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Prediction"]


@dataclass(frozen=True)
class Prediction:
    """``K`` scene modes per scene, their probabilities and decoded futures.

    Leading dims ``B`` (scenes) and ``K`` (modes); ``N`` agents, ``M`` lanes, ``Tf`` future
    frames (the scene's frames after the current one), all in the scene's world frame.

    Attributes:
        final_lane: ``(B, K, N)`` int64 final-lane factor of each mode, ``M`` = null.
        a2a: ``(B, K, N, N)`` int64 :class:`~ctt_rl.modes.Homotopy`, symmetric.
        log_prob: ``(B, K)`` float32 log-probability of each mode (log-softmax over the
            ``K`` candidates of the joint scorer, or of the summed factor marginals with
            ``predict(ranking="marginal")``; ``-inf`` where ``mode_valid`` is false).
        mode_valid: ``(B, K)`` bool, the candidate exists (fewer than ``K`` may exist).
        xy: ``(B, K, N, Tf, 2)`` float32 [m] decoded positions.
        heading: ``(B, K, N, Tf)`` float32 [rad].
        speed: ``(B, K, N, Tf)`` float32 [m/s].
        a2l_marginal: ``(B, N, M + 1)`` float32 marginal probabilities of the final lane.
        a2a_marginal: ``(B, N, N, 3)`` float32 marginal probabilities of the homotopy.
    """

    final_lane: torch.Tensor
    a2a: torch.Tensor
    log_prob: torch.Tensor
    mode_valid: torch.Tensor
    xy: torch.Tensor
    heading: torch.Tensor
    speed: torch.Tensor
    a2l_marginal: torch.Tensor
    a2a_marginal: torch.Tensor

    @property
    def ml_index(self) -> torch.Tensor:
        """``(B,)`` int64 index of the most likely mode."""
        return self.log_prob.argmax(-1)

    @property
    def num_modes(self) -> int:
        """``K``."""
        return self.log_prob.shape[-1]
