"""Tests of ``ctt-rl demo``'s episode-0 label: the GIF's episode starts where the table's
episode 0 does, and the label is not claimed where it fails."""

from __future__ import annotations

import numpy as np
import pytest

from ctt_rl.train.demo import episode_rng, gif_starts_episode_0


@pytest.mark.parametrize("seed", [0, 7, 10_000, 2**40 + 3])
def test_the_gif_episode_starts_where_the_tables_episode_0_does(seed: int) -> None:
    """``env.reset(seed=seed)`` (gymnasium) and ``evaluate``'s episode 0 draw alike."""
    from gymnasium.utils.seeding import np_random

    assert gif_starts_episode_0(seed)
    gym_rng, _ = np_random(seed)
    want = np.random.default_rng(np.random.SeedSequence([seed, 0])).random(8)
    assert np.array_equal(gym_rng.random(8), want)
    assert np.array_equal(episode_rng(seed, 0).random(8), want)
    assert not np.array_equal(episode_rng(seed, 1).random(8), want)


def test_the_demo_label_is_not_claimed_where_it_fails() -> None:
    assert not gif_starts_episode_0(2**100)  # entropy longer than NumPy's pool
