"""Tests of what both models share (ctt_rl.model.base): argument checks, settings.

Bad arguments are one clear ``TypeError`` / ``ValueError`` from the CTT and the no-mode
baseline alike, never a silent default or a torch error.
"""

from __future__ import annotations

import pytest
import torch
from ctt_cases import NOMODE, TINY, build

from ctt_rl.model.base import SceneModel, check_positive_int, no_condition
from ctt_rl.model.dynamics import DynamicsBounds


@pytest.fixture(scope="module", params=["ctt", "nomode"])
def any_model(request, model, baseline) -> SceneModel:
    return model if request.param == "ctt" else baseline


def test_both_models_are_scene_models_with_their_settings():
    for cfg in (TINY, NOMODE):
        m = build(cfg)
        assert isinstance(m, SceneModel) and m.cfg is cfg
        assert (m.lane_points, m.num_hist, m.num_fut, m.dt) == (20, 6, 20, 0.2)
        assert m.bounds == DynamicsBounds()


@pytest.mark.parametrize("method", ["predict", "propose"])
def test_an_unbatched_scene_is_a_type_error_saying_how_to_batch_it(any_model, batch, method):
    with pytest.raises(TypeError, match=r"SceneBatch, got Scene; .*collate\(\[scene\]\)"):
        getattr(any_model, method)(batch[0])
    with pytest.raises(TypeError, match="SceneBatch, got dict"):
        getattr(any_model, method)({"agent_xy": None})
    with pytest.raises(TypeError, match="encoded must be an Encoded"):
        getattr(any_model, method)(batch, encoded=object())


@pytest.mark.parametrize("chunk", [0, -2])
def test_chunk_below_one_is_a_value_error(any_model, batch, chunk):
    with pytest.raises(ValueError, match=rf"chunk must be >= 1, got {chunk}"):
        any_model.predict(batch, chunk=chunk)
    with pytest.raises(TypeError, match="chunk must be an int"):
        any_model.predict(batch, chunk=1.5)


@pytest.mark.parametrize("k", [2.0, "3", True])
def test_num_modes_not_an_int_is_a_type_error(any_model, batch, k):
    with pytest.raises(TypeError, match="num_modes must be an int"):
        any_model.predict(batch, num_modes=k)


def test_check_positive_int_and_no_condition():
    assert check_positive_int("x", 3) == 3 and check_positive_int("x", torch.tensor(2).item()) == 2
    with pytest.raises(TypeError, match="x must be an int >= 1 or so"):
        check_positive_int("x", 1.0, " or so")
    with pytest.raises(ValueError, match="x must be >= 1, got 0"):
        check_positive_int("x", 0)
    assert no_condition(None) and no_condition((None, None)) and no_condition([None, None])
    assert not no_condition((torch.zeros(1), None)) and not no_condition((None,))
