"""experiments/diagnose_ranking.py on a tiny dataset and checkpoints."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from ctt_rl.data.dataset import SceneDataset
from ctt_rl.metrics import METRIC_KEYS
from ctt_rl.model.checkpoint import load_model
from ctt_rl.modes import relabel
from experiments.diagnose_ranking import VARIANTS, consistent_first
from experiments.diagnose_ranking import main as diag_main

torch.set_num_threads(1)


def test_diagnose_ranking_variants(data, ckpts, capsys) -> None:
    ctt, nomode = ckpts
    argv = ["--ckpt", str(ctt), "--data", str(data), "--modes", "3", "--threads", "1"]
    assert diag_main([*argv, "--max-batches", "1"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["variant"] for r in rows] == list(VARIANTS)
    for r in rows:
        assert set(METRIC_KEYS) <= set(r) and 0 <= r["sm_ml_correct_agent"] <= 1
    # a re-ranking: the same candidates and decodes, so the cover does not move
    by = {r["variant"]: r for r in rows}
    assert by["consistent_scorer"]["sm_cover_agent"] == by["scorer"]["sm_cover_agent"]
    assert by["consistent_marginal"]["min_ade"] == by["marginal"]["min_ade"]
    # consistent-first: make mode 2 (not the most likely) the only one whose factors are
    # its decode's own labels; it goes on top, the others keep their order behind it
    model = load_model(ctt).eval()
    batch = SceneDataset(data).shard(0)
    with torch.no_grad():
        raw = model.predict(batch, num_modes=3)
    rel = relabel(batch, raw.xy, raw.heading, raw.speed)
    fl, hh = (rel.final_lane + 1) % (batch.num_lanes + 1), (rel.a2a + 1) % 3  # all wrong
    fl[:, 2], hh[:, 2] = rel.final_lane[:, 2], rel.a2a[:, 2]
    lp = torch.log_softmax(torch.tensor([[0.0, -1.0, -2.0]]).expand(batch.batch_size, 3), -1)
    made = dataclasses.replace(raw, final_lane=fl, a2a=hh, log_prob=lp)
    out = consistent_first(batch, made)
    assert (out.ml_index == 2).all()
    assert (out.log_prob[:, 0] > out.log_prob[:, 1]).all()  # the others keep their order
    assert torch.allclose(out.log_prob.exp().sum(-1), torch.ones(batch.batch_size), atol=1e-5)
    # a scene without a consistent mode is left as it was; an invalid mode stays -inf
    made.mode_valid[0, 2] = False
    made.log_prob[0] = torch.log_softmax(torch.tensor([0.0, -1.0, -math.inf]), -1)
    out = consistent_first(batch, made)
    assert torch.equal(out.log_prob[0], made.log_prob[0])
    assert torch.isneginf(out.log_prob[0, 2])
    rc = None
    try:
        diag_main(["--ckpt", str(data / "missing.pt"), "--data", str(data)])
    except SystemExit as e:
        rc = e.code
    assert rc == 2
    with pytest.raises(SystemExit):
        diag_main(["--ckpt", str(nomode), "--data", str(data)])
