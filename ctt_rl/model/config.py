"""The one frozen configuration of the CTT network (CPU-sized defaults)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["LEAN_CTT_CONFIG", "CTTConfig"]


@dataclass(frozen=True)
class CTTConfig:
    """Architecture, sampler and loss settings of :class:`~ctt_rl.model.ctt.CTT`.

    The reference release's numbers are noted where the CPU default differs.

    Attributes:
        d_model: node token width.
        d_edge: edge token width.
        heads: attention heads.
        enc_blocks: encoder blocks (each: T, A, L, A-L attention + GNN edge update).
        a2l_history: the encoder's agent-lane edges (A→L attention, edge update and
            pooling) on every history frame; ``False``: on the current frame only (the
            history tokens then learn of the lanes through time attention). Same
            parameters either way.
        scorer_rounds: GNN rounds of the joint scene-mode scorer.
        dec_layers: decoder layers per refinement round.
        refine_rounds: one-shot refinement rounds ``R`` (reference 5).
        dec_stride: future frames per decoder token (each token emits the controls of
            ``dec_stride`` frames; 1 = a token per frame).
        dec_lanes: lanes each agent attends to in the decoder (nearest, chosen lane
            always included).
        num_modes: ``K`` candidates kept by the sampler (reference 30).
        train_modes: candidates scored per scene in training (GT at index 0).
        decode_train_modes: sampled modes decoded per scene in training for the
            consistency losses (besides the ground truth).
        free_factors: factors enumerated by the importance sampler (reference 6).
        values_per_factor: values kept per enumerated factor (reference 5).
        diverse_lane_samples: give the GT lane's left/right neighbours its probability
            when sampling training candidates.
        use_dynamics: roll decoded controls through unicycle dynamics (else the decoder
            outputs position increments).
        mode_supervision: ``False`` builds the no-mode baseline: ``num_modes`` learned
            latent codes, trained by a min-over-K reconstruction loss.
        w_a2l, w_a2a, w_sm, w_con: weights of the mode and consistency terms (reference 5).
        w_xy, w_yaw: reconstruction weights (reference 4, 1).
        w_effort, w_jerk, w_collision: regularisation weights.
        dropout: dropout in the feed-forward blocks.
    """

    d_model: int = 64
    d_edge: int = 32
    heads: int = 4
    enc_blocks: int = 2
    a2l_history: bool = True
    scorer_rounds: int = 2
    dec_layers: int = 1
    refine_rounds: int = 3
    dec_stride: int = 4
    dec_lanes: int = 6
    num_modes: int = 30
    train_modes: int = 12
    decode_train_modes: int = 2
    free_factors: int = 6
    values_per_factor: int = 5
    diverse_lane_samples: bool = True
    use_dynamics: bool = True
    mode_supervision: bool = True
    w_a2l: float = 5.0
    w_a2a: float = 5.0
    w_sm: float = 5.0
    w_con: float = 5.0
    w_xy: float = 4.0
    w_yaw: float = 1.0
    w_effort: float = 0.01
    w_jerk: float = 0.01
    w_collision: float = 1.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "d_model",
            "d_edge",
            "heads",
            "enc_blocks",
            "refine_rounds",
            "dec_stride",
            "dec_lanes",
            "num_modes",
            "train_modes",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"CTTConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("scorer_rounds", "dec_layers", "decode_train_modes"):
            if getattr(self, name) < 0:
                raise ValueError(f"CTTConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model ({self.d_model}) must be a multiple of heads ({self.heads})")
        weights = [f.name for f in dataclasses.fields(self) if f.name.startswith("w_")]
        for name in (*weights, "dropout"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"CTTConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.dropout >= 1:
            raise ValueError(f"CTTConfig.dropout must be < 1, got {self.dropout}")
        if not 1 <= self.values_per_factor or self.free_factors < 0:
            raise ValueError("values_per_factor >= 1 and free_factors >= 0")

    def to_dict(self) -> dict:
        """Plain dict (stored in checkpoints).

        The fields of :data:`_LATER_FIELDS` appear only when they differ from their
        default, so a default config's dict (and every earlier checkpoint's, which lacks
        them) stays as it was: checkpoints, ``--init`` and ``--resume`` compare equal.
        """
        d = dataclasses.asdict(self)
        for name in _LATER_FIELDS:
            if d[name] == _FIELD_DEFAULTS[name]:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CTTConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown CTTConfig keys: {sorted(unknown)}")
        return cls(**d)


# fields added after the v1 checkpoint, stored only when not at their default (to_dict)
_LATER_FIELDS = ("a2l_history",)
_FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(CTTConfig)}


LEAN_CTT_CONFIG = CTTConfig(d_model=32, d_edge=16, enc_blocks=1, refine_rounds=1, a2l_history=False)
"""The lean traffic network chosen by measured speed and held-out accuracy of equal-length
training runs (docs/LEAN_CTT.md): about 5x less time per call than the default, 136 k
parameters against 729 k. The shipped checkpoint's config (v2, ``checkpoints/MODEL_CARD.md``)."""
