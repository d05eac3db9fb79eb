"""The README's examples: its Python blocks run, and its (and docs/'s) ``ctt-rl`` commands parse.

A renamed option or a changed API otherwise leaves the README wrong without a test
failing. The commands are parsed by the real ``ctt-rl`` parser (nothing is run: most are
hour-long jobs); the Python blocks are executed as they stand.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from ctt_rl.train.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))


def blocks(lang: str, path: Path = README) -> list[str]:
    """A markdown file's fenced code blocks of one language, in order."""
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), re.S | re.M)


def commands() -> list[str]:
    """Every ``ctt-rl`` command line of the README's and docs/'s shell blocks.

    Continuation lines are joined and comments dropped.
    """
    out = []
    for block in (b for path in (README, *DOCS) for b in blocks("sh", path)):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("#", 1)[0].strip()
            if line.startswith("ctt-rl "):
                out.append(line)
    return out


def test_readme_has_examples() -> None:
    assert len(blocks("python")) >= 1
    assert len(commands()) >= 15


@pytest.mark.parametrize("line", commands())
def test_readme_command_parses(line: str) -> None:
    argv = shlex.split(line)[1:]
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse: an unknown option or a bad value
        pytest.fail(f"README command does not parse (exit {e.code}): {line}")
    assert args.command == argv[0]


PYTHON_BLOCKS = [(path, i) for path in (README, *DOCS) for i in range(len(blocks("python", path)))]


@pytest.mark.parametrize(
    ("path", "index"), PYTHON_BLOCKS, ids=[f"{p.name}-{i}" for p, i in PYTHON_BLOCKS]
)
def test_python_block_runs(path: Path, index: int) -> None:
    code = blocks("python", path)[index]
    namespace: dict = {"__name__": "readme"}
    exec(compile(code, f"{path.name} python block {index}", "exec"), namespace)
    env = namespace.get("env")
    if env is not None:
        env.close()


@pytest.mark.parametrize("path", [README, *DOCS], ids=lambda p: p.name)
def test_relative_links_resolve(path: Path) -> None:
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text())
    local = [x for x in links if "://" not in x]
    assert local or path != README
    missing = [x for x in local if not (path.parent / x).exists()]
    assert not missing, f"{path.name} links to missing files: {missing}"
