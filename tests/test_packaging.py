"""The design layout installs under one namespace: envs/, agents/, train/ -> ctt_rl.*."""

import subprocess
import sys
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


def test_shipped_checkpoint_loads_and_is_in_the_wheel(tmp_path):
    from ctt_rl.pretrained import PRETRAINED_PATH, load_pretrained

    assert PRETRAINED_PATH.is_file() and PRETRAINED_PATH.stat().st_size < 10_000_000
    model = load_pretrained()
    assert not model.training and model.cfg.mode_supervision
    assert (PRETRAINED_PATH.parent / "MODEL_CARD.md").is_file()
