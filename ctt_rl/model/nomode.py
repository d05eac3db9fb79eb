"""The no-mode baseline of the CTT: ``K`` learned latent codes instead of scene modes.

The same encoder and decoder as the CTT (:class:`~ctt_rl.model.base.SceneModel`), but no
marginal heads, sampler or scorer: the decoder is conditioned on ``K`` learned latent
codes (added to its queries), trained by a min-over-``K`` reconstruction loss, and a
head on the pooled agent tokens ranks the codes. Its predictions carry the scene modes
its decoded futures fall into (relabelled), so they compare with the CTT's.
"""

from __future__ import annotations

from typing import NoReturn

import torch
import torch.nn.functional as F
from torch import nn

from ctt_rl.model.base import RANKINGS, SceneModel, no_condition
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.encoder import NEG, Encoded, append_null
from ctt_rl.model.layers import MLP, masked_mean
from ctt_rl.model.losses import best_of_k, trajectory_terms
from ctt_rl.model.types import Prediction
from ctt_rl.modes import Homotopy, relabel
from ctt_rl.scene import SceneBatch

__all__ = ["NoModeCTT"]


class NoModeCTT(SceneModel):
    """The no-mode baseline (``CTTConfig.mode_supervision=False``).

    Args:
        cfg: architecture and loss settings (default: :class:`CTTConfig` with
            ``mode_supervision=False``); ``num_modes`` is the number of latent codes.
        lane_points: ``P``, points per lane segment of the data.
        num_hist: history frames of the data.
        num_fut: future frames of the data.
        dt: frame step [s].

    Raises:
        ValueError: ``cfg.mode_supervision`` is true.
    """

    def __init__(
        self,
        cfg: CTTConfig | None = None,
        lane_points: int = 20,
        num_hist: int = 6,
        num_fut: int = 20,
        dt: float = 0.2,
    ):
        cfg = cfg or CTTConfig(mode_supervision=False)
        if cfg.mode_supervision:
            raise ValueError(
                "NoModeCTT is the no-mode baseline: its config needs mode_supervision=False "
                "(build_model(cfg, ...) builds the class a config describes)"
            )
        super().__init__(cfg, lane_points, num_hist, num_fut, dt)
        # Nothing reads the last block's a2a edges (the decoder builds its own): no
        # update there, so that every parameter is trained.
        self._init_encoder(update_last_aa=False)
        self.latent = nn.Parameter(torch.randn(cfg.num_modes, cfg.d_model) * 0.1)
        self.latent_head = MLP(cfg.d_model, cfg.num_modes)
        self._init_decoder()

    def _marginal_logits(
        self,
        batch: SceneBatch,
        x_now: torch.Tensor,
        x_l: torch.Tensor,
        pooled_al: torch.Tensor,
        pooled_aa: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Uniform logits: ``(B, N, M + 1)`` a2l (padded lanes excluded), ``(B, N, N, 3)``."""
        n, m = x_now.shape[1], x_l.shape[1]
        lane_logit = x_now.new_zeros(x_now.shape[0], n, m)
        lane_logit = lane_logit.masked_fill(~batch.lane_valid[:, None], NEG)
        a2l_logits = append_null(lane_logit)
        return a2l_logits, x_now.new_zeros(x_now.shape[0], n, n, len(Homotopy))

    def _code_logits(self, enc: Encoded) -> torch.Tensor:
        """``(B, num_modes)`` logits of the latent codes, from the pooled current tokens."""
        return self.latent_head(masked_mean(enc.x_a[:, :, -1], enc.valid_now, 1))

    def loss(self, batch: SceneBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Total training loss and every term by name.

        Terms: ``xy``, ``yaw`` (reconstruction under the best of the ``K`` codes, by
        mean displacement), ``latent`` (cross-entropy of the code head against that
        best code), ``effort``, ``jerk``, ``collision`` (regularisation).
        """
        cfg = self.cfg
        enc = self.encode(batch)
        b = batch.batch_size
        lat = self.latent[None].expand(b, -1, -1)
        dec = self.decode(batch, enc, None, None, latent=lat)
        best = best_of_k(batch, enc.valid_now, dec["xy"])
        terms = trajectory_terms(batch, enc.valid_now, dec, best, self.dt, self.num_fut)
        terms["latent"] = F.cross_entropy(self._code_logits(enc), best)
        total = (
            cfg.w_xy * terms["xy"]
            + cfg.w_yaw * terms["yaw"]
            + terms["latent"]
            + cfg.w_effort * terms["effort"]
            + cfg.w_jerk * terms["jerk"]
            + cfg.w_collision * terms["collision"]
        )
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def propose(
        self,
        batch: SceneBatch,
        num_modes: int | None = None,
        condition: tuple[torch.Tensor, torch.Tensor] | None = None,
        encoded: Encoded | None = None,
        ranking: str = "scorer",
    ) -> NoReturn:
        """Always an error: latent codes are not scene modes until decoded.

        The arguments are :meth:`CTT.propose <ctt_rl.model.ctt.CTT.propose>`'s, checked
        the same way first.

        Raises:
            TypeError: a bad ``batch``, ``num_modes`` or ``encoded``.
            ValueError: ``num_modes`` below 1, an unknown ``ranking``, else always (use
                :meth:`predict`).
        """
        self._check_call(batch, num_modes, encoded=encoded)
        if ranking not in RANKINGS:
            raise ValueError(f"ranking must be one of {RANKINGS}, got {ranking!r}")
        raise ValueError("the no-mode baseline has no scene modes to propose; use predict")

    @torch.no_grad()
    def predict(
        self,
        batch: SceneBatch,
        num_modes: int | None = None,
        condition: tuple[torch.Tensor, torch.Tensor] | None = None,
        autoregressive: bool = False,
        chunk: int = 10,
        encoded: Encoded | None = None,
        ranking: str = "scorer",
    ) -> Prediction:
        """The first ``min(K, num_modes)`` latent codes decoded, ranked by the code head.

        The arguments are :meth:`CTT.predict <ctt_rl.model.ctt.CTT.predict>`'s; every
        code is decoded at once (``chunk`` is only checked). ``final_lane`` / ``a2a``
        are the scene-mode labels of the decoded futures, and the marginals their
        probability-weighted frequencies.

        Returns:
            :class:`~ctt_rl.model.types.Prediction` with ``min(K, cfg.num_modes)`` modes,
            all valid.

        Raises:
            TypeError: a bad ``batch``, ``num_modes``, ``chunk`` or ``encoded``.
            ValueError: ``num_modes`` or ``chunk`` below 1, an unknown ``ranking``,
                ``"marginal"`` (no factor marginals of its own), or a condition.
        """
        k = self._check_call(batch, num_modes, chunk, encoded)
        if ranking not in RANKINGS:
            raise ValueError(f"ranking must be one of {RANKINGS}, got {ranking!r}")
        enc = self.encode(batch) if encoded is None else encoded
        b = enc.valid_now.shape[0]
        if not no_condition(condition):
            raise ValueError("the no-mode baseline cannot be conditioned on scene modes")
        if ranking != "scorer":
            raise ValueError("the no-mode baseline ranks its codes by its own head only")
        k = min(k, self.cfg.num_modes)
        lat = self.latent[None, :k].expand(b, -1, -1)
        dec = self.decode(batch, enc, None, None, latent=lat, autoregressive=autoregressive)
        logits = self._code_logits(enc)[:, :k]
        modes = relabel(batch, dec["xy"], dec["heading"], dec["speed"])
        m = batch.num_lanes
        prob = logits.softmax(-1)
        a2l_m = (F.one_hot(modes.final_lane, m + 1).float() * prob[..., None, None]).sum(1)
        a2a_m = (F.one_hot(modes.a2a, 3).float() * prob[..., None, None, None]).sum(1)
        return Prediction(
            final_lane=modes.final_lane,
            a2a=modes.a2a,
            log_prob=logits.log_softmax(-1),
            mode_valid=torch.ones(b, k, dtype=torch.bool, device=logits.device),
            xy=dec["xy"],
            heading=dec["heading"],
            speed=dec["speed"],
            a2l_marginal=a2l_m,
            a2a_marginal=a2a_m,
        )
