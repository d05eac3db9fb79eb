"""The design layout installs under one namespace: envs/, agents/, train/ -> ctt_rl.*."""

import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import ctt_rl.agents
import ctt_rl.envs
import ctt_rl.train

ROOT = Path(__file__).resolve().parents[1]


def test_subpackages_map_to_their_folders(tmp_path):
    assert Path(ctt_rl.envs.__file__).resolve() == ROOT / "envs" / "__init__.py"
    assert Path(ctt_rl.agents.__file__).resolve() == ROOT / "agents" / "__init__.py"
    assert Path(ctt_rl.train.__file__).resolve() == ROOT / "train" / "__init__.py"
    # outside the source tree (pytest puts it on sys.path) no top-level module exists
    code = "import importlib.util as u; print([m for m in ('envs', 'agents', 'train') if u.find_spec(m)])"  # noqa: E501
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, check=True, capture_output=True, text=True
    )
    assert out.stdout.strip() == "[]"


def test_wheel_has_only_the_ctt_rl_namespace(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("ctt_rl-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"ctt_rl", wheel.name.split("-py")[0] + ".dist-info"}
    for mod in ("envs", "agents", "train", "data"):
        assert f"ctt_rl/{mod}/__init__.py" in names
    assert "ctt_rl/train/generate.py" in names
    assert "ctt_rl/checkpoints/ctt_default.pt" in names
    assert "ctt_rl/checkpoints/MODEL_CARD.md" in names
    for name in ("policies.json", "POLICY_CARD.md", "merge_mode_ppo.zip", "highway_mode_ppo.zip"):
        assert f"ctt_rl/policies/{name}" in names


def test_shipped_checkpoint_loads_and_is_in_the_wheel(tmp_path):
    from ctt_rl.pretrained import PRETRAINED_PATH, load_pretrained

    assert PRETRAINED_PATH.is_file() and PRETRAINED_PATH.stat().st_size < 10_000_000
    model = load_pretrained()
    assert not model.training and model.cfg.mode_supervision
    assert (PRETRAINED_PATH.parent / "MODEL_CARD.md").is_file()


def test_every_shipped_policy_loads_and_acts_in_its_environment():
    """The shipped policies exist for every scenario and fit its spaces; one trained on
    older revisions of the environment (until the benchmark re-ships them) loads with a
    warning that its recorded results do not apply."""
    import gymnasium as gym
    import numpy as np

    import ctt_rl
    from ctt_rl.envs.config import revision_record
    from ctt_rl.train.benchmark_config import SCENARIO_IDS, SHIP

    shipped = ctt_rl.shipped_policies()
    assert set(shipped) == {f"{s}/{p}" for s in SCENARIO_IDS for p in SHIP}
    for key, meta in sorted(shipped.items()):
        assert Path(meta["file"]).stat().st_size < 1_000_000, key
        assert meta["held_out"]["episodes"] >= 100 and meta["command"].startswith("ctt-rl ")
        today = revision_record(meta["scenario"], meta["action_type"])
        current = {k: meta.get(k, 1) for k in today} == today
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model = ctt_rl.load_policy(meta["scenario"], meta["planner"])
        # a policy trained on other revisions of the environment still loads, and says so
        stale = [w for w in caught if "results do not apply" in str(w.message)]
        assert (not stale) if current else len(stale) == 1, key
        kw_env = meta.get("env", {})  # e.g. route_obs=False for a policy of older revisions
        env = gym.make(SCENARIO_IDS[meta["scenario"]], action_type=meta["action_type"], **kw_env)
        obs, _ = env.reset(seed=0)
        kw = {"action_masks": env.unwrapped.action_masks()} if meta["algo"] == "MaskablePPO" else {}
        action, _ = model.predict(obs, deterministic=True, **kw)
        assert env.action_space.contains(np.asarray(action).astype(env.action_space.dtype)), key
        if kw:
            assert kw["action_masks"][int(action)], key  # a feasible mode
        env.close()
