"""A planner that follows a plain-text instruction (the paper's LLM loop, no remote model).

``LanguagePlanner("Ego does not pass agent 1")`` parses the instruction with
:func:`ctt_rl.language_parser.parse_scene_mode` into factor constraints, asks the CTT for the
``K`` most likely scene modes that honour them (``condition=``), takes the most likely
one, and returns the feasible ``mode`` action closest to it: the lane option equal to
that mode's ego final lane and the homotopy slot equal to its ego-vs-relevant-car
homotopy, ties broken by the CTT prior. Constraints on other factors (another pair,
another car's lane) shape which mode the CTT ranks first; the executed action still
clamps only the ego's lane and its homotopy with the nearest car.
"""

from __future__ import annotations

import numpy as np
import torch

from ctt_rl.envs.config import HOMOTOPY_OPTIONS
from ctt_rl.envs.core import DrivingCore
from ctt_rl.language import ModeConstraints
from ctt_rl.language_parser import parse_scene_mode
from ctt_rl.modes import label_scene_modes

__all__ = ["LanguagePlanner"]


class LanguagePlanner:
    """``policy(core, rng)`` choosing the mode an instruction asks for (module doc).

    Args:
        instruction: scene-mode text in :mod:`ctt_rl.language`'s grammar (agent 0 is
            the ego; agent ``k`` is the ``k``-th simulated car, nearest first at the
            start).
    """

    def __init__(self, instruction: str) -> None:
        self.instruction = instruction
        self.last: dict | None = None

    def constraints(self, core: DrivingCore, scene: int) -> ModeConstraints:
        """The instruction's constraints in scene ``scene``'s current CTT input.

        Raises:
            LanguageError: quoting the phrase that does not parse or apply here.
        """
        dec = core.decision
        if dec is None:
            raise ValueError("LanguagePlanner needs action_type='mode'")
        s = dec.batch[scene]
        start = label_scene_modes(s).current_lane
        # agent ids are the env's slots; a cropped CTT input (crop_agents) holds only the
        # first ones, and the slots above hold no agent (no start lane: M)
        n = _num_slots(core)
        start = torch.cat([start, start.new_full((n - s.num_agents,), s.num_lanes)])
        return parse_scene_mode(
            self.instruction,
            s.lane_id,
            num_agents=n,
            start_lane=start,
            lane_relation=s.lane_relation,
        )

    @torch.no_grad()
    def __call__(self, core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
        """``(B, 1)`` mode actions."""
        dec = core.decision
        if dec is None:
            raise ValueError("LanguagePlanner needs action_type='mode'")
        batch = dec.batch
        b, n, m = batch.batch_size, _num_slots(core), batch.num_lanes
        parts = [self.constraints(core, i).to_factors(n, m) for i in range(b)]
        final = torch.stack([p[0] for p in parts])
        a2a = torch.stack([p[1] for p in parts])
        here = torch.zeros(b, n, dtype=torch.bool)
        here[:, : batch.num_agents] = batch.agent_valid[:, :, batch.current]
        pair = here[:, :, None] & here[:, None, :]
        eye = torch.eye(n, dtype=torch.bool)[None]
        absent = ((final >= 0) & ~here).any(-1) | ((a2a >= 0) & ~pair & ~eye).flatten(1).any(-1)
        if bool(absent.any()):
            i = int(torch.nonzero(absent)[0])
            raise ValueError(
                f"instruction {self.instruction!r} names an agent that is not on the road in "
                f"scene {i} (present: {torch.nonzero(here[i]).flatten().tolist()})"
            )
        a2a = torch.where(pair, a2a, -1)  # the diagonal S of absent agents is not a factor
        nb = batch.num_agents  # every agent named is among the CTT input's (checked above)
        final, a2a = final[:, :nb], a2a[:, :nb, :nb]
        assert core.model is not None
        pred = core.model.predict(
            batch, num_modes=core.cfg.num_modes, condition=(final, a2a), encoded=dec.enc
        )
        rows = torch.arange(b)
        ml = pred.ml_index
        ego_lane = pred.final_lane[rows, ml, 0]  # (B,)
        rel = dec.relevant[:, 0]
        ego_h = pred.a2a[rows, ml, 0, rel.clamp_min(0)]
        na = core.cfg.num_scene_modes  # at the first pace
        a = torch.arange(na)
        lane_of = dec.lane_idx[:, 0].gather(1, (a // len(HOMOTOPY_OPTIONS)).expand(b, -1))
        hom_of = torch.tensor([int(h) for h in HOMOTOPY_OPTIONS])[a % len(HOMOTOPY_OPTIONS)]
        score = 2.0 * (lane_of == ego_lane[:, None]).float()
        score += ((hom_of[None] == ego_h[:, None]) & (rel[:, None] >= 0)).float()
        score += dec.prior[:, 0]  # in [0, 1]: breaks ties by the CTT prior
        score = torch.where(dec.mask[:, 0], score, -1.0)
        choice = score.argmax(-1)
        self.last = {"final_lane": final, "a2a": a2a, "ego_lane": ego_lane, "ego_h": ego_h}
        return choice.numpy()[:, None]


def _num_slots(core: DrivingCore) -> int:
    """The env's agent slots (the ids an instruction may name)."""
    assert core.state is not None
    return core.state.num_agents
