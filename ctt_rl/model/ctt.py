"""The Categorical Traffic Transformer (DESIGN §3).

Pipeline: relative features → encoder (factorised edge-augmented attention over time,
agents and lanes, interleaved with GNN edge and node updates;
:mod:`~ctt_rl.model.encoder`) → marginal mode heads (a2l with a fixed null logit, a2a
symmetrised) → importance sampler (enumerates the most uncertain factors near the ego,
keeps the top ``K``; :mod:`~ctt_rl.model.sampler`) → energy-based joint scorer ``g(SM)``
(:mod:`~ctt_rl.model.scorer`) → decoder conditioned on the scene mode through its edges
(one-shot with ``R`` refinement rounds, or autoregressive) → unicycle dynamics
(:mod:`~ctt_rl.model.decoder`). The loss terms are in :mod:`~ctt_rl.model.losses`; the
no-mode baseline is :class:`~ctt_rl.model.nomode.NoModeCTT`, and :func:`build_model`
builds whichever of the two a :class:`~ctt_rl.model.config.CTTConfig` describes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ctt_rl.model.base import RANKINGS, SceneModel, no_condition
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.encoder import NEG, Encoded, append_null
from ctt_rl.model.layers import MLP
from ctt_rl.model.losses import consistency_terms, ground_truth, masked_ce, trajectory_terms
from ctt_rl.model.nomode import NoModeCTT
from ctt_rl.model.sampler import Candidates, sample_modes
from ctt_rl.model.scorer import Scorer
from ctt_rl.model.types import Prediction
from ctt_rl.modes import Homotopy
from ctt_rl.scene import SceneBatch

__all__ = ["CTT", "Proposal", "build_model"]


@dataclass
class Proposal:
    """``K`` ranked candidate scene modes per scene, not decoded yet (:meth:`CTT.propose`).

    Attributes:
        final_lane: ``(B, K, N)`` int64 (``M`` = null).
        a2a: ``(B, K, N, N)`` int64, symmetric, diagonal ``S``.
        log_prob: ``(B, K)`` float32 log-probability of each candidate (``-inf`` where
            ``mode_valid`` is false).
        mode_valid: ``(B, K)`` bool.
        enc: the scenes' encoding, for :meth:`CTT.decode`.
    """

    final_lane: torch.Tensor
    a2a: torch.Tensor
    log_prob: torch.Tensor
    mode_valid: torch.Tensor
    enc: Encoded

    def pick(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The factors of candidates ``index`` (``(B, J)`` int64) to decode.

        Returns:
            ``final_lane (B, J, N)`` and ``a2a (B, J, N, N)``.
        """
        rows = torch.arange(index.shape[0], device=index.device)[:, None]
        return self.final_lane[rows, index], self.a2a[rows, index]


class CTT(SceneModel, Scorer):
    """The Categorical Traffic Transformer.

    Args:
        cfg: architecture and loss settings (``mode_supervision`` must be true; the
            no-mode baseline is :class:`~ctt_rl.model.nomode.NoModeCTT`, and
            :func:`build_model` picks the class from the config).
        lane_points: ``P``, points per lane segment of the data.
        num_hist: history frames of the data.
        num_fut: future frames of the data.
        dt: frame step [s].

    Raises:
        ValueError: ``cfg.mode_supervision`` is false.
    """

    def __init__(
        self,
        cfg: CTTConfig | None = None,
        lane_points: int = 20,
        num_hist: int = 6,
        num_fut: int = 20,
        dt: float = 0.2,
    ):
        cfg = cfg or CTTConfig()
        if not cfg.mode_supervision:
            raise ValueError(
                "CTT is the mode-supervised model; a config with mode_supervision=False is "
                "the no-mode baseline: build it with build_model(cfg, ...) or NoModeCTT"
            )
        super().__init__(cfg, lane_points, num_hist, num_fut, dt)
        d, e = cfg.d_model, cfg.d_edge
        self._init_encoder()
        # marginal heads
        self.a2l_head = MLP(2 * d + 2 * e, 1, d)
        self.a2a_head = MLP(2 * d + 2 * e, len(Homotopy), d)
        self._init_scorer()
        self._init_decoder()

    def _marginal_logits(
        self,
        batch: SceneBatch,
        x_now: torch.Tensor,
        x_l: torch.Tensor,
        pooled_al: torch.Tensor,
        pooled_aa: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Marginal heads: ``(B, N, M + 1)`` a2l logits, ``(B, N, N, 3)`` symmetric a2a.

        Padded lanes get ``-1e9``; the null lane's logit is the fixed 0.
        """
        n, m = x_now.shape[1], x_l.shape[1]
        lane_logit = self.a2l_head(
            torch.cat(
                [
                    x_now[:, :, None].expand(-1, -1, m, -1),
                    x_l[:, None].expand(-1, n, -1, -1),
                    pooled_al,
                ],
                -1,
            )
        )[..., 0]
        lane_logit = lane_logit.masked_fill(~batch.lane_valid[:, None], NEG)
        a2l_logits = append_null(lane_logit)
        hh = self.a2a_head(
            torch.cat(
                [
                    x_now[:, :, None].expand(-1, -1, n, -1),
                    x_now[:, None].expand(-1, n, -1, -1),
                    pooled_aa,
                ],
                -1,
            )
        )
        a2a_logits = (hh + hh.transpose(1, 2)) / 2
        return a2l_logits, a2a_logits

    def sample_modes(
        self,
        batch: SceneBatch,
        enc: Encoded,
        k: int,
        condition: tuple[torch.Tensor, torch.Tensor] | None = None,
        gt: tuple[torch.Tensor, torch.Tensor] | None = None,
        diverse_lanes: bool = False,
    ) -> Candidates:
        """Importance-sample ``k`` candidate scene modes per scene from ``enc``'s marginals.

        :func:`ctt_rl.model.sampler.sample_modes` with this model's config; the
        arguments are that function's.
        """
        return sample_modes(
            self.cfg,
            batch,
            enc.a2l_logits,
            enc.a2a_logits,
            enc.valid_now,
            k,
            condition=condition,
            gt=gt,
            diverse_lanes=diverse_lanes,
        )

    # ------------------------------------------------------------------ losses
    @staticmethod
    def ground_truth(batch: SceneBatch) -> tuple[torch.Tensor, ...]:
        """GT factors ``(final_lane (B, N), a2a (B, N, N), final_valid (B, N), a2a_valid)``.

        See :func:`ctt_rl.model.losses.ground_truth`.
        """
        return ground_truth(batch)

    def loss(self, batch: SceneBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Total training loss and every term by name.

        Terms: ``a2l``, ``a2a`` (marginal cross-entropy), ``sm`` (joint scorer
        cross-entropy over the candidates, GT at index 0), ``xy``, ``yaw``
        (reconstruction under the GT mode), ``a2l_con``, ``a2a_con`` (ReLU of minus the
        margin of the conditioned class, over the decoded modes), ``effort``, ``jerk``,
        ``collision`` (regularisation).
        """
        cfg = self.cfg
        enc = self.encode(batch)
        gl, gh, fvalid, hvalid = ground_truth(batch)
        n = gl.shape[1]
        upper = torch.triu(torch.ones(n, n, dtype=torch.bool, device=gl.device), 1)
        pv = hvalid & upper
        terms: dict[str, torch.Tensor] = {}
        terms["a2l"] = masked_ce(enc.a2l_logits, gl, fvalid)
        terms["a2a"] = masked_ce(enc.a2a_logits, gh, pv)
        cand = self.sample_modes(
            batch, enc, cfg.train_modes, gt=(gl, gh), diverse_lanes=cfg.diverse_lane_samples
        )
        g = self.score_modes(batch, enc, cand)
        terms["sm"] = F.cross_entropy(g, torch.zeros(g.shape[0], dtype=torch.long, device=g.device))
        kd = min(1 + cfg.decode_train_modes, cand.final_lane.shape[1])
        dec = self.decode(batch, enc, cand.final_lane[:, :kd], cand.a2a[:, :kd])
        dec_valid = cand.valid[:, :kd]
        terms.update(trajectory_terms(batch, enc.valid_now, dec, 0, self.dt, self.num_fut))
        con_l, con_h = consistency_terms(
            batch, enc.valid_now, dec, cand.final_lane[:, :kd], cand.a2a[:, :kd], dec_valid
        )
        terms["a2l_con"], terms["a2a_con"] = con_l, con_h
        total = (
            cfg.w_a2l * terms["a2l"]
            + cfg.w_a2a * terms["a2a"]
            + cfg.w_sm * terms["sm"]
            + cfg.w_xy * terms["xy"]
            + cfg.w_yaw * terms["yaw"]
            + cfg.w_con * (terms["a2l_con"] + terms["a2a_con"])
            + cfg.w_effort * terms["effort"]
            + cfg.w_jerk * terms["jerk"]
            + cfg.w_collision * terms["collision"]
        )
        return total, {k: float(v.detach()) for k, v in terms.items()}

    # ------------------------------------------------------------------ prediction
    def _check_condition(
        self, batch: SceneBatch, enc: Encoded, condition: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Validate a ``(final_lane (B, N), a2a (B, N, N))`` condition; ``ValueError`` if bad.

        ``None`` and ``(None, None)`` are no condition; one ``None`` leaves all its factors
        free. Agents absent at the current frame have no factors: their entries must be
        ``-1`` (free) or what a :class:`~ctt_rl.model.types.Prediction` holds for them
        (``final_lane`` null ``M``, ``a2a`` ``S``, so a predicted mode can be fed back),
        and are returned as ``-1``: they change no output.
        """
        if no_condition(condition):
            return None
        b, n = enc.valid_now.shape
        m = batch.num_lanes
        if not isinstance(condition, (tuple, list)) or len(condition) != 2:
            raise ValueError("condition must be a pair (final_lane (B, N), a2a (B, N, N))")
        dev = enc.x_l.device
        free = (torch.full((b, n), -1, device=dev), torch.full((b, n, n), -1, device=dev))
        raw = [
            f if x is None else torch.as_tensor(x, device=dev)
            for x, f in zip(condition, free, strict=True)
        ]
        for name, x in zip(("final_lane", "a2a"), raw, strict=True):
            if x.is_floating_point() and not torch.equal(x, x.round()):
                raise ValueError(f"condition {name} must hold integers, got {x.dtype} fractions")
        fl, hh = (x.long() for x in raw)
        if fl.shape != (b, n) or hh.shape != (b, n, n):
            raise ValueError(
                f"condition must be (final_lane ({b}, {n}), a2a ({b}, {n}, {n})), got "
                f"{tuple(fl.shape)}, {tuple(hh.shape)}"
            )
        if ((fl < -1) | (fl > m)).any():
            raise ValueError(
                f"condition final_lane values must be -1 (free) or a lane index in [0, {m}] "
                f"({m} = null), got {sorted(set(fl[(fl < -1) | (fl > m)].tolist()))}"
            )
        if ((hh < -1) | (hh > len(Homotopy) - 1)).any():
            raise ValueError(
                "condition a2a values must be -1 (free) or a Homotopy class 0..2 (S, CW, CCW), "
                f"got {sorted(set(hh[(hh < -1) | (hh > 2)].tolist()))}"
            )
        # absent agents have no factors: a Prediction's null lane / S for them mean free
        gone = ~enc.valid_now
        fl = fl.masked_fill(gone & (fl == m), -1)
        hh = hh.masked_fill((gone[:, :, None] | gone[:, None, :]) & (hh == Homotopy.S), -1)
        absent = ((fl >= 0) | (hh >= 0).any(-1) | (hh >= 0).any(-2)) & gone
        if absent.any():
            bi, ai = (int(i) for i in absent.nonzero()[0])
            raise ValueError(
                f"condition fixes a factor of agent {ai} of scene {bi}, which is not present "
                f"at the current frame; pass -1 (free) for it (or the null lane {m} as "
                "final_lane and S in its a2a row and column, as a Prediction holds)"
            )
        lane_ok = F.pad(batch.lane_valid, (0, 1), value=True).gather(1, fl.clamp_min(0))
        if ((fl >= 0) & ~lane_ok).any():
            bi, ai = (int(i) for i in ((fl >= 0) & ~lane_ok).nonzero()[0])
            raise ValueError(
                f"condition final_lane of agent {ai} of scene {bi} names lane {int(fl[bi, ai])}, "
                "a padded (invalid) lane"
            )
        if not torch.equal(hh, hh.transpose(1, 2)):
            raise ValueError("condition a2a must be symmetric (a2a[b, i, j] == a2a[b, j, i])")
        diag = hh.diagonal(dim1=1, dim2=2)
        if ((diag != -1) & (diag != Homotopy.S)).any():
            raise ValueError("condition a2a diagonal must be -1 or S (an agent with itself)")
        return fl, hh

    @torch.no_grad()
    def propose(
        self,
        batch: SceneBatch,
        num_modes: int | None = None,
        condition: tuple[torch.Tensor, torch.Tensor] | None = None,
        encoded: Encoded | None = None,
        ranking: str = "scorer",
    ) -> Proposal:
        """The ``K`` ranked candidate scene modes of :meth:`predict`, without decoding them.

        A caller that executes one mode per scene (the environment's traffic) draws it
        from ``log_prob`` and decodes only that one (:meth:`Proposal.pick`,
        :meth:`decode`): the decoder treats every mode on its own, so those
        trajectories equal :meth:`predict`'s for the same mode, at ``1 / K`` of the
        decoding cost.

        Args:
            batch: the scenes.
            num_modes: ``K`` (default ``cfg.num_modes``).
            condition: as in :meth:`predict`.
            encoded: ``self.encode(batch)`` when the caller already has it.
            ranking: one of :data:`RANKINGS`.

        Returns:
            :class:`Proposal`.

        Raises:
            TypeError: ``batch`` is not a :class:`~ctt_rl.scene.SceneBatch` (collate a
                single :class:`~ctt_rl.scene.Scene`), or ``num_modes`` is not an integer.
            ValueError: ``num_modes < 1``, a bad ``condition`` or an unknown ``ranking``.
        """
        k = self._check_call(batch, num_modes, encoded=encoded)
        if ranking not in RANKINGS:
            raise ValueError(f"ranking must be one of {RANKINGS}, got {ranking!r}")
        enc = self.encode(batch) if encoded is None else encoded
        cond = self._check_condition(batch, enc, condition)
        cand = self.sample_modes(batch, enc, k, condition=cond)
        if ranking == "scorer":
            g = self.score_modes(batch, enc, cand)
        else:
            g = cand.marginal_logp.masked_fill(~cand.valid, NEG)
        logp = g.log_softmax(-1).masked_fill(~cand.valid, -math.inf)
        return Proposal(cand.final_lane, cand.a2a, logp, cand.valid, enc)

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
        """``K`` scene modes, their probabilities and everyone's decoded futures.

        Deterministic: the sampler enumerates, it does not draw.

        Args:
            batch: scenes (as built by :mod:`ctt_rl.data`).
            num_modes: ``K >= 1`` (``None``: ``cfg.num_modes``).
            condition: ``(final_lane (B, N), a2a (B, N, N))`` int64 with ``-1`` for free
                factors (:meth:`ctt_rl.language.ModeConstraints.to_factors` builds it);
                every returned mode honours the fixed ones. ``None`` or ``(None, None)``:
                unconditioned; one ``None`` element leaves all its factors free. Agents
                absent at the current frame take ``-1`` or the values a Prediction gives
                them (null lane ``M``, ``S``), so ``(p.final_lane[:, k], p.a2a[:, k])``
                of a prediction ``p`` is a valid condition.
            autoregressive: use the autoregressive decoder.
            chunk: modes decoded at once (memory), ``>= 1``.
            encoded: ``self.encode(batch)`` when the caller already has it (the
                environment encodes once per decision for the observation and reuses it).
            ranking: one of :data:`RANKINGS`, what ``log_prob`` (and so ``ml_index``)
                comes from; the candidates and their decodes do not depend on it.

        Returns:
            :class:`~ctt_rl.model.types.Prediction`.

        Raises:
            TypeError: ``batch`` is not a :class:`~ctt_rl.scene.SceneBatch` (collate a
                single :class:`~ctt_rl.scene.Scene`), or ``num_modes`` / ``chunk`` is not
                an integer.
            ValueError: ``num_modes`` or ``chunk`` below 1, a bad ``condition`` or an
                unknown ``ranking``.
        """
        k = self._check_call(batch, num_modes, chunk, encoded)
        prop = self.propose(batch, k, condition, encoded=encoded, ranking=ranking)
        enc = prop.enc
        parts = [
            self.decode(
                batch,
                enc,
                prop.final_lane[:, i : i + chunk],
                prop.a2a[:, i : i + chunk],
                autoregressive=autoregressive,
            )
            for i in range(0, prop.final_lane.shape[1], chunk)
        ]
        dec = {key: torch.cat([p[key] for p in parts], 1) for key in parts[0]}
        return Prediction(
            final_lane=prop.final_lane,
            a2a=prop.a2a,
            log_prob=prop.log_prob,
            mode_valid=prop.mode_valid,
            xy=dec["xy"],
            heading=dec["heading"],
            speed=dec["speed"],
            a2l_marginal=enc.a2l_logits.softmax(-1),
            a2a_marginal=enc.a2a_logits.softmax(-1),
        )


def build_model(
    cfg: CTTConfig | None = None,
    lane_points: int = 20,
    num_hist: int = 6,
    num_fut: int = 20,
    dt: float = 0.2,
) -> SceneModel:
    """The network a config describes, freshly initialised.

    :class:`CTT`, or with ``cfg.mode_supervision=False`` the no-mode baseline
    :class:`~ctt_rl.model.nomode.NoModeCTT` (checkpoints store the flag in their config).

    Args:
        cfg: architecture and loss settings (default :class:`CTTConfig`).
        lane_points: ``P``, points per lane segment of the data.
        num_hist: history frames of the data.
        num_fut: future frames of the data.
        dt: frame step [s].
    """
    cfg = cfg or CTTConfig()
    cls = CTT if cfg.mode_supervision else NoModeCTT
    return cls(cfg, lane_points, num_hist, num_fut, dt)
