"""What the CTT and its no-mode baseline share: settings, encoder, decoder, API checks.

:class:`SceneModel` combines the :class:`~ctt_rl.model.encoder.Encoder` and
:class:`~ctt_rl.model.decoder.Decoder` parts and checks the arguments of ``predict`` /
``propose``; :class:`~ctt_rl.model.ctt.CTT` and
:class:`~ctt_rl.model.nomode.NoModeCTT` add their own heads, losses and predictions.
"""

from __future__ import annotations

import numbers
from typing import Any

from ctt_rl.model.config import CTTConfig
from ctt_rl.model.decoder import Decoder
from ctt_rl.model.dynamics import DynamicsBounds
from ctt_rl.model.encoder import Encoded, Encoder
from ctt_rl.scene import Scene, SceneBatch

__all__ = ["RANKINGS", "SceneModel", "check_positive_int", "no_condition"]

RANKINGS = ("scorer", "marginal")
"""How :meth:`CTT.predict <ctt_rl.model.ctt.CTT.predict>` ranks its ``K`` candidate scene
modes: ``"scorer"`` by the energy-based joint scorer ``g(SM)`` (the paper's, the
default), ``"marginal"`` by the sum of the factors' marginal log-probabilities (the
importance sampler's own order)."""


class SceneModel(Encoder, Decoder):
    """The settings, encoder and decoder of a CTT model (no parameters of its own).

    Subclasses create their layers in ``__init__`` after calling this one: the
    encoder's, their heads, the decoder's, in that order (a seeded model's initial
    weights depend on it).

    Args:
        cfg: architecture and loss settings.
        lane_points: ``P``, points per lane segment of the data.
        num_hist: history frames of the data.
        num_fut: future frames of the data.
        dt: frame step [s].
    """

    def __init__(self, cfg: CTTConfig, lane_points: int, num_hist: int, num_fut: int, dt: float):
        super().__init__()
        self.cfg, self.lane_points, self.num_hist, self.num_fut, self.dt = (
            cfg,
            lane_points,
            num_hist,
            num_fut,
            dt,
        )
        self.bounds = DynamicsBounds()

    def _check_call(
        self, batch: SceneBatch, num_modes: Any, chunk: Any = 1, encoded: Any = None
    ) -> int:
        """``K`` of a ``predict`` / ``propose`` call, after checking its arguments.

        Raises:
            TypeError: ``batch`` is not a :class:`~ctt_rl.scene.SceneBatch` (an unbatched
                :class:`~ctt_rl.scene.Scene` included), ``encoded`` is not an
                :class:`~ctt_rl.model.encoder.Encoded`, or ``num_modes`` / ``chunk`` is
                not an integer.
            ValueError: ``num_modes`` or ``chunk`` below 1.
        """
        if not isinstance(batch, SceneBatch):
            hint = (
                "; batch a single scene with ctt_rl.scene.collate([scene])"
                if isinstance(batch, Scene)
                else ""
            )
            raise TypeError(f"batch must be a SceneBatch, got {type(batch).__name__}{hint}")
        if encoded is not None and not isinstance(encoded, Encoded):
            raise TypeError(
                f"encoded must be an Encoded (model.encode(batch)), got {type(encoded).__name__}"
            )
        check_positive_int("chunk", chunk)
        if num_modes is None:
            return self.cfg.num_modes
        return check_positive_int(
            "num_modes", num_modes, f" or None (the model's {self.cfg.num_modes})"
        )


def no_condition(condition: Any) -> bool:
    """``condition`` is ``None`` or ``(None, None)`` (no factor fixed)."""
    if condition is None:
        return True
    pair = isinstance(condition, (tuple, list)) and len(condition) == 2
    return pair and condition[0] is None and condition[1] is None


def check_positive_int(name: str, value: Any, alt: str = "") -> int:
    """``value`` as an int ``>= 1``.

    Raises:
        TypeError: a non-integer (``bool`` included).
        ValueError: below 1.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int >= 1{alt}, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1{alt}, got {value}")
    return int(value)
