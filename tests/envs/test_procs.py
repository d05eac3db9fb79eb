"""The multi-process SB3 env (``ctt_rl.envs.procs.ProcVecEnv``): step-by-step equal to one
``CTTVecEnv`` of all the scenes without the CTT (IDM traffic, trajectory actions), reseeded
and resumed alike; SB3's contract (shapes, terminal observations, time-limit flags,
get_attr / set_attr / env_method rules, frames); workers' errors re-raised with their
type and message, a rejected mode step changing nothing; clean close; ``make_sb3_vec`` and
``train-rl --num-procs``."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from ctt_rl.envs.config import InvalidActionError
from ctt_rl.envs.procs import ProcVecEnv, make_sb3_vec
from ctt_rl.envs.sb3 import CTTVecEnv

torch.set_num_threads(1)

# IDM traffic and trajectory actions: no CTT; 2 s episodes of 2 decisions end often
TINY = {
    "scenario": "merge",
    "action_type": "trajectory",
    "traffic": "idm",
    "num_agents": 6,
    "num_modes": 2,
    "episode_sec": 2.0,
}


@pytest.fixture(scope="module")
def pair():
    """``(ProcVecEnv of 3 scenes in 2 workers, CTTVecEnv of the 3 scenes)``, seed 5."""
    pv = make_sb3_vec(num_envs=3, num_procs=2, seed=5, render_mode="rgb_array", **TINY)
    assert isinstance(pv, ProcVecEnv)
    yield pv, CTTVecEnv(num_envs=3, seed=5, **TINY)
    pv.close()


def assert_same_obs(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def assert_same_step(a: tuple, b: tuple) -> None:
    """Two ``step`` results (obs, rewards, dones, infos) are equal."""
    assert_same_obs(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert a[1].dtype == b[1].dtype == np.float32 and a[2].dtype == b[2].dtype == bool
    for da, db in zip(a[3], b[3], strict=True):
        assert da.keys() == db.keys()
        for key in ("metrics", "reward_terms", "TimeLimit.truncated"):
            assert da[key] == db[key]
        if "terminal_observation" in da:
            for k, v in da["terminal_observation"].items():
                np.testing.assert_array_equal(v, db["terminal_observation"][k])


def run_both(pv: ProcVecEnv, one: CTTVecEnv, steps: int, seed: int) -> int:
    """Step both with the same random actions; check every step; return episodes ended."""
    rng = np.random.default_rng(seed)
    ended = 0
    for _ in range(steps):
        a = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        got, want = pv.step(a), one.step(a)
        assert_same_step(got, want)
        ended += int(want[2].sum())
    assert pv.rng_state() == one.rng_state()
    return ended


def test_equal_to_one_env_of_all_scenes_reseeded_and_resumed(pair) -> None:
    pv, one = pair
    assert pv.offsets == [0, 2, 3] and pv.num_envs == 3
    assert pv.rng_state() == one.rng_state()  # SeedSequence(5).spawn(3), sliced
    assert_same_obs(pv.reset(), one.reset())
    # autoresets (all scenes end together): worker 1, without the first finished scene,
    # seeds its CTT generator from a copy, so every generator advances as in one env
    assert run_both(pv, one, 4, seed=0) >= 6
    assert pv.seed(7) == one.seed(7) == [7, 7, 7]
    assert_same_obs(pv.reset(), one.reset())
    # resume from generator states (train-rl's checkpoints)
    state = pv.rng_state()
    one.set_rng_state(state)
    pv.set_rng_state(state)
    assert pv.rng_state() == state == one.rng_state()
    with pytest.raises(ValueError, match="2 generator states for 3 scenes"):
        pv.set_rng_state(state[:2])


def test_sb3_contract_shapes_terminal_observations_and_time_limits(pair) -> None:
    pv, _ = pair
    obs = pv.reset()
    assert set(obs) == set(pv.observation_space.spaces)
    for k, space in pv.observation_space.spaces.items():
        assert obs[k].shape == (3, *space.shape) and obs[k].dtype == space.dtype
    a = np.stack([pv.action_space.sample() for _ in range(3)])
    saw_end = False
    pv.step_async(a)
    with pytest.raises(RuntimeError, match=r"a step is pending; step_wait\(\) first"):
        pv.rng_state()  # the step's replies come first
    steps = [pv.step_wait(), pv.step(a)]  # 2 s episodes, a decision a second: all end
    for obs, reward, done, infos in steps:
        assert reward.shape == done.shape == (3,) and len(infos) == 3
        assert all(obs[k].shape[0] == 3 for k in obs)
        for i, d in enumerate(infos):
            assert ("terminal_observation" in d) == bool(done[i])
            if done[i]:
                saw_end = True
                assert isinstance(d["TimeLimit.truncated"], bool)
                assert set(d["terminal_observation"]) == set(obs)
                assert d["terminal_observation"]["ego"].shape == (15,)
                assert d["episode_metrics"] == d["metrics"]
    assert saw_end


def test_attributes_methods_and_frames(pair) -> None:
    pv, _ = pair
    pv.reset()
    assert pv.get_attr("render_mode") == ["rgb_array"] * 3 and pv.get_attr("num_envs", 2) == [3]
    pv.set_attr("tag", 1)
    pv.set_attr("tag", 2, indices=[2, 1, 0])
    assert pv.get_attr("tag") == [2, 2, 2] and pv.get_attr("tag", indices=np.int64(2)) == [2]
    with pytest.raises(ValueError, match=r"set_attr\('tag'\): the 3 scenes share one adapter"):
        pv.set_attr("tag", 3, indices=[0])
    with pytest.raises(IndexError, match=r"env indices \[3\] outside \[0, 3\)"):
        pv.get_attr("tag", indices=[3])
    with pytest.raises(AttributeError, match="no_such"):
        pv.get_attr("no_such")
    assert not pv.has_attr("no_such") and pv.has_attr("action_masks")
    with pytest.raises(ValueError, match=r"env_method\('seed'\): the 3 scenes share"):
        pv.env_method("seed", 0, indices=0)
    masks = pv.env_method("action_masks", indices=[2, 0])  # per scene: any subset
    assert len(masks) == 2 and masks[0].shape == (5,) and masks[0].all()
    assert pv.action_masks().shape == (3, 5)
    # a method of the workers' envs only: each index gets its worker's result
    now = pv.env_method("reset_scenes", [])  # resets nothing, observes
    assert [o["ego"].shape for o in now] == [(2, 15), (2, 15), (1, 15)] and now[0] is now[1]
    assert pv.env_is_wrapped(object) == [False] * 3
    pv.set_attr("render_mode", None)  # the parent's and the workers'
    assert pv.render_mode is None
    with pytest.warns(UserWarning, match=r"get_images\(\) needs render_mode='rgb_array'"):
        assert pv.get_images() == [None] * 3
    pv.set_attr("render_mode", "rgb_array")


def test_rgb_array_frames_come_from_the_workers(pair) -> None:
    pv, _ = pair
    with pytest.raises(ValueError, match=r"ProcVecEnv: render_mode 'human'"):
        ProcVecEnv(num_envs=2, num_procs=2, render_mode="human", **TINY)
    assert pv.metadata["render_fps"] == 1 and "rgb_array" in pv.metadata["render_modes"]
    pv.reset()
    frames = pv.get_images()
    assert len(frames) == 3
    assert all(f.dtype == np.uint8 and f.shape == (480, 480, 3) for f in frames)
    assert isinstance(make_sb3_vec(num_envs=2, seed=0, **TINY), CTTVecEnv)


def test_worker_errors_reraise_with_their_type_and_message(pair) -> None:
    pv, _ = pair
    with pytest.raises(InvalidActionError, match=re.escape("expected 6 values (3, 1, 2)")):
        pv.step(np.zeros((2, 2), dtype=np.float32))
    # raised in a worker: the same exception, its worker named in a note
    with pytest.raises(IndexError, match="list index out of range") as err:
        pv.env_method("reset_scenes", [5])
    assert any("ProcVecEnv worker 0" in n for n in getattr(err.value, "__notes__", ["worker 0"]))
    assert pv.rng_state() == pv.env_method("rng_state")[0]  # the pipes are still in step
    # an error while building a worker's env: the one-process env's exception
    bad = {**TINY, "traffic": "ctt", "checkpoint": "/nonexistent/ctt.pt"}
    with pytest.raises(Exception) as single:
        CTTVecEnv(num_envs=1, **bad)
    with pytest.raises(type(single.value), match=re.escape(str(single.value))):
        ProcVecEnv(num_envs=2, num_procs=2, **bad)
    with pytest.raises(ValueError, match=r"num_procs must be in \[1, num_envs=2\], got 3"):
        ProcVecEnv(num_envs=2, num_procs=3, **TINY)
    with pytest.raises(TypeError, match="unknown keyword argument"):
        ProcVecEnv(num_envs=2, num_procs=2, trafic="idm")


def test_close_ends_the_workers_and_a_dead_worker_is_an_error() -> None:
    pv = ProcVecEnv(num_envs=2, num_procs=2, seed=0, **TINY)
    procs = pv.processes
    procs[1].kill()
    procs[1].join()
    with pytest.raises(RuntimeError, match=r"worker 1 \(pid \d+\) died"):
        pv.rng_state()
    with pytest.raises(RuntimeError, match="reset\\(\\) first"):
        pv.step(np.zeros((2, 2), dtype=np.float32))
    pv.close()
    pv.close()  # twice is fine
    assert all(not p.is_alive() and p.exitcode is not None for p in procs)  # reaped
    assert procs[0].exitcode == 0
    with pytest.raises(RuntimeError, match="closed"):
        pv.reset()


def test_masked_mode_action_is_rejected_by_its_worker_and_changes_nothing() -> None:
    kw = {**TINY, "action_type": "mode", "episode_sec": 4.0, "infeasible": "raise"}
    pv = ProcVecEnv(num_envs=2, num_procs=2, seed=0, **kw)
    try:
        first = pv.reset()
        masks = np.stack(pv.env_method("action_masks"))  # MaskablePPO's call
        assert masks.shape == (2, pv.action_space.n) and masks.any(-1).all()
        assert not masks[1].all()  # scene 1 (worker 1's first) has masked modes
        ok = masks.argmax(-1)
        bad = ok.copy()
        bad[1] = int(np.flatnonzero(~masks[1])[0])
        msg = re.escape(
            f"masked (infeasible) mode action(s) at (scene, agent) [[0, 0]]: [{bad[1]}]"
        )
        with pytest.raises(InvalidActionError, match=msg) as err:
            pv.step(bad)
        assert any("scenes 1..1" in n for n in getattr(err.value, "__notes__", ["scenes 1..1"]))
        now = [o for part in pv.env_method("reset_scenes", []) for o in [part]]
        for k, v in first.items():  # no worker stepped: every scene as it was
            np.testing.assert_array_equal(np.concatenate([now[0][k][:1], now[1][k]]), v)
        obs, _, _, _ = pv.step(ok)  # the step can be retried
        assert (obs["ego"][:, 7] > first["ego"][:, 7]).all()  # elapsed time
    finally:
        pv.close()


def test_train_rl_takes_num_procs(tmp_path) -> None:
    from ctt_rl.train.cli import build_parser
    from ctt_rl.train.train_rl import train_rl
    from ctt_rl.train.train_rl_config import config_from_args

    argv = ["train-rl", "--env", "ctt_rl/Merge-v0", "--action-type", "meta", "--algo", "PPO"]
    argv += ["--steps", "8", "--out", str(tmp_path / "run")]
    cfg = config_from_args(build_parser().parse_args([*argv, "--num-procs", "2"]))
    assert cfg.num_procs == 2 and cfg.train_kwargs()["num_procs"] == 2
    assert config_from_args(build_parser().parse_args(argv)).num_procs == 1  # the default
    with pytest.raises(ValueError, match="num_procs=3 exceeds num_envs=2"):
        train_rl("ctt_rl/Merge-v0", "meta", "PPO", 8, tmp_path / "run", num_envs=2, num_procs=3)
    assert not (tmp_path / "run").exists()  # refused before anything is written
