"""Dataset pipelines: simulate highway-env logs, import CommonRoad files, as shards.

Both write the same format (:mod:`ctt_rl.data.dataset`). A generation run is split into
jobs of ``episodes_per_shard`` episodes, one shard each; every episode is seeded from
``(seed, scenario, episode)``, so the data do not depend on the number of workers or on
interruptions. Rerunning the same command resumes: finished shards are verified and
kept, the rest are produced; more episodes extend a dataset, fewer are refused (use a
new ``--out``). An import resumes only from the same files (matched by content).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ctt_rl.argtypes import nonnegative_float, positive_float, positive_int
from ctt_rl.data.commonroad import load_commonroad
from ctt_rl.data.dataset import (
    DatasetError,
    atomic_write_bytes,
    read_manifest,
    read_shard,
    write_manifest,
    write_shard,
)
from ctt_rl.data.highway import (
    SCENARIOS,
    TRAFFIC_PRESETS,
    TrafficConfig,
    check_scenario,
    simulate_episode,
)
from ctt_rl.data.ngsim import HELD_OUT, position_overlap, split_recordings
from ctt_rl.data.recording import Recording
from ctt_rl.data.windows import WindowConfig, cut_windows
from ctt_rl.scene import SceneBatch, collate
from ctt_rl.train.options import add_options, config_kwargs, option

__all__ = [
    "GenerateConfig",
    "IMPORT_WINDOW",
    "TRAFFIC_OPTIONS",
    "WINDOW_OPTIONS",
    "add_generate_arguments",
    "add_import_arguments",
    "config_from_args",
    "episode_seed",
    "generate_dataset",
    "import_commonroad",
    "import_ngsim",
    "import_window_from_args",
]

TRAFFIC_OPTIONS: dict[str, dict[str, Any]] = {"duration": {"type": positive_float}}
"""The :class:`~ctt_rl.data.highway.TrafficConfig` fields that are ``generate`` options,
with their extras (:mod:`ctt_rl.train.options`; the data layer knows no command line)."""

WINDOW_OPTIONS: dict[str, dict[str, Any]] = {
    "stride_sec": {"flag": "--stride", "type": nonnegative_float},
    "egos_per_time": {"type": positive_int},
}
"""The :class:`~ctt_rl.data.windows.WindowConfig` fields that are options, with their
extras: ``generate`` takes ``--stride`` (simulated logs have their ego), ``import-commonroad``
both."""

IMPORT_WINDOW = WindowConfig(min_fut_sec=0.4)
"""The windows ``import-commonroad`` cuts where its options leave them: a recording may end
0.4 s after a window's current frame (its last frames padded invalid)."""


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """One simulated dataset.

    Attributes:
        scenario: the highway-env road (:data:`~ctt_rl.data.highway.SCENARIOS`).
        episodes: simulated episodes.
        seed: base seed: episode ``k`` is seeded from ``(seed, scenario, k)``.
        episodes_per_shard: episodes per shard file, the unit of resuming.
        lane_points: points per lane segment.
        max_segment_length: longest lane segment [m].
        traffic: traffic randomisation.
        window: window cutting.
    """

    scenario: str = option(choices=SCENARIOS, help="the highway-env road")
    episodes: int = option(20, type=positive_int)
    seed: int = 0
    episodes_per_shard: int = option(5, type=positive_int)
    lane_points: int = option(20, flag=None)
    max_segment_length: float = option(50.0, flag=None)
    traffic: TrafficConfig = option(TrafficConfig(), flag=None)  # options: TRAFFIC_OPTIONS
    window: WindowConfig = option(WindowConfig(), flag=None)  # options: WINDOW_OPTIONS

    def __post_init__(self) -> None:
        check_scenario(self.scenario)
        if self.episodes < 1 or self.episodes_per_shard < 1:
            raise ValueError("episodes and episodes_per_shard must be >= 1")
        w, dt = self.window, self.traffic.dt
        fut = w.num_fut if w.min_fut_sec is None else max(1, round(w.min_fut_sec / w.step_sec))
        needed = _window_frames(w, dt)  # log frames of one window
        if round(self.traffic.duration / dt) < needed:  # simulate_episode logs this many
            raise ValueError(
                f"duration {self.traffic.duration:g} s is too short for one window "
                f"({w.hist_sec:g} s history + {fut * w.step_sec:g} s future at a {dt:g} s "
                f"log step): give --duration {needed * dt:.4g} or more"
            )

    def settings(self) -> dict:
        """What determines the data (everything but the episode count)."""
        d = dataclasses.asdict(self)
        d.pop("episodes")
        return json.loads(json.dumps(d))  # the form it takes in the manifest (no tuples)


def episode_seed(seed: int, scenario: str, episode: int) -> np.random.SeedSequence:
    """The seed of one episode, independent of workers and of the other episodes."""
    return np.random.SeedSequence([int(seed), SCENARIOS.index(scenario), int(episode)])


def _pad(batch: SceneBatch, window: WindowConfig) -> SceneBatch:
    return batch.pad(N=window.max_agents, M=window.max_lanes)


def _init_worker() -> None:
    """One intra-op thread per worker process: the pool already fills the cores."""
    torch.set_num_threads(1)


def _run_job(args: tuple[GenerateConfig, int, str]) -> dict:
    cfg, job, out = args
    first = job * cfg.episodes_per_shard
    episodes = range(first, min(cfg.episodes, first + cfg.episodes_per_shard))
    scenes, vehicles, crashes = [], 0, 0
    for ep in episodes:
        rec, info = simulate_episode(
            cfg.scenario,
            episode_seed(cfg.seed, cfg.scenario, ep),
            cfg.traffic,
            num_points=cfg.lane_points,
            max_segment_length=cfg.max_segment_length,
            name=f"{cfg.scenario}/seed{cfg.seed}/episode{ep}",
        )
        scenes += cut_windows(rec, cfg.window)
        vehicles += info["vehicles"]
        crashes += info["crashes"]
    if not scenes:  # e.g. every episode ended early: its ego left the road or crashed
        raise DatasetError(
            f"job {job}: episodes {list(episodes)} produced no window; simulate longer "
            "episodes (--duration) or put more of them in a shard (--episodes-per-shard)"
        )
    batch = _pad(collate(scenes), cfg.window)
    return write_shard(
        Path(out) / f"shard-{job:05d}.pt",
        batch,
        {"job": job, "episodes": list(episodes), "vehicles": vehicles, "crashes": crashes},
    )


def _differences(had: dict, want: dict, limit: int = 4) -> str:
    """The settings that differ, ``key: had -> asked`` (nested keys dotted), the first few."""

    def flat(d: Any, prefix: str = "") -> dict[str, Any]:
        if not isinstance(d, dict):
            return {prefix[:-1]: d}
        return {k: v for key, sub in d.items() for k, v in flat(sub, f"{prefix}{key}.").items()}

    a, b = flat(json.loads(json.dumps(had))), flat(json.loads(json.dumps(want)))
    keys = [k for k in sorted(set(a) | set(b)) if a.get(k, "unset") != b.get(k, "unset")]
    said = [f"{k}: {a.get(k, 'unset')} -> {b.get(k, 'unset')}" for k in keys[:limit]]
    more = f", and {len(keys) - limit} more" if len(keys) > limit else ""
    return "; ".join(said) + more if keys else "the same values in another form"


def _existing(out: Path, settings: dict, kind: str) -> dict[int, dict]:
    """Verified shards of an earlier run with the same settings (for resuming)."""
    if not (out / "manifest.json").exists():
        return {}
    manifest = read_manifest(out)
    if manifest.get("kind") != kind:
        raise DatasetError(
            f"{out}: holds a {manifest.get('kind')} dataset, not a {kind} one; choose another "
            "--out or delete it first"
        )
    if manifest.get("settings") != settings:
        diff = _differences(manifest.get("settings") or {}, settings)
        raise DatasetError(
            f"{out}: holds a dataset made with other settings ({diff}); choose another --out "
            "or delete it first"
        )
    done = {}
    for r in manifest.get("shards", []):
        try:
            read_shard(out / r["file"], r)
        except DatasetError as e:
            print(f"warning: {e}; it will be regenerated", file=sys.stderr)
            continue
        done[r["job"]] = r
    return done


def generate_dataset(
    cfg: GenerateConfig, out: str | os.PathLike, *, workers: int = 1, progress: bool = True
) -> dict:
    """Simulate ``cfg.episodes`` episodes and write them as a dataset (resumable).

    Args:
        cfg: what to generate.
        out: the dataset directory (created; resumed when it holds the same settings,
            extended when ``cfg`` asks for more episodes than it holds).
        workers: processes (``> 1`` uses a process pool).
        progress: show a progress bar on stderr.

    Returns:
        The final manifest.

    Raises:
        DatasetError: ``out`` holds a dataset of other settings or of more episodes
            (shrinking it would leave its other shards unlisted), before anything is
            written.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = cfg.settings()
    jobs = -(-cfg.episodes // cfg.episodes_per_shard)
    done = _existing(out, settings, "highway-env")
    had = read_manifest(out).get("episodes", 0) if (out / "manifest.json").exists() else 0
    if had > cfg.episodes:
        raise DatasetError(
            f"{out}: holds a dataset of {had} episodes, more than the {cfg.episodes} asked; "
            "choose another --out (or delete it first)"
        )
    # drop partial last shards of a smaller earlier run (the run extends them)
    done = {
        j: r
        for j, r in done.items()
        if j < jobs
        and r["episodes"]
        == list(
            range(j * cfg.episodes_per_shard, min(cfg.episodes, (j + 1) * cfg.episodes_per_shard))
        )
    }
    todo = [j for j in range(jobs) if j not in done]

    def save(complete: bool) -> dict:
        manifest = {
            "kind": "highway-env",
            "settings": settings,
            "episodes": cfg.episodes,
            "planned_shards": jobs,
            "complete": complete,
            "shards": [done[j] for j in sorted(done)],
        }
        write_manifest(out, manifest)
        return manifest

    save(complete=not todo)
    bar = tqdm(
        total=jobs,
        initial=jobs - len(todo),
        desc=f"generate {cfg.scenario}",
        unit="shard",
        disable=not progress,
    )
    args = [(cfg, j, str(out)) for j in todo]
    if workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(
            max_workers=min(workers, len(todo)), initializer=_init_worker
        ) as pool:
            for record in pool.map(_run_job, args):
                done[record["job"]] = record
                save(complete=len(done) == jobs)
                bar.update(1)
                bar.set_postfix(windows=sum(r["windows"] for r in done.values()))
    else:
        for a in args:
            record = _run_job(a)
            done[record["job"]] = record
            save(complete=len(done) == jobs)
            bar.update(1)
            bar.set_postfix(windows=sum(r["windows"] for r in done.values()))
    bar.close()
    return save(complete=True)


def _file_record(path: str) -> dict[str, str]:
    """What identifies an imported file: its name and the SHA-256 of its content."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"name": os.path.basename(path), "sha256": digest.hexdigest()}


def _check_sources(out: Path, files: list[dict[str, str]]) -> None:
    """Refuse to resume an import into ``out`` that was made from other files.

    Raises:
        DatasetError: naming the files ``out`` was imported from.
    """
    if not (out / "manifest.json").exists():
        return
    manifest = read_manifest(out)
    had = manifest.get("settings", {}).get("files")
    if manifest.get("kind") != "commonroad" or had == files:
        return  # another kind is refused by _existing
    if had and all(isinstance(h, str) for h in had):  # imports that recorded names only
        raise DatasetError(
            f"{out}: holds an import that recorded only its files' names ({', '.join(had)}), "
            "not their content; import into another --out"
        )
    names = ", ".join(str(h.get("name")) if isinstance(h, dict) else str(h) for h in had or [])
    raise DatasetError(
        f"{out}: holds a dataset imported from other files ({names or 'none'}; matched by "
        "content); choose another --out or delete it first"
    )


def import_commonroad(
    files: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    window: WindowConfig | None = None,
    *,
    lane_points: int = 20,
    max_segment_length: float = 50.0,
    progress: bool = True,
    recordings: Sequence[Recording] | None = None,
) -> dict:
    """Import CommonRoad scenarios as a dataset, one shard per file.

    Recordings shorter than a full window keep whatever future they have (at least
    ``window.min_fut_sec``, default 0.4 s: two model steps); missing frames are padded
    invalid. The manifest records each file's name and SHA-256: rerunning the import
    into ``out`` resumes only from files of the same content.

    Args:
        files: the ``.xml`` files.
        out: the dataset directory.
        window: window cutting (default :data:`IMPORT_WINDOW`).
        lane_points: points per lane segment.
        max_segment_length: longest lane segment [m].
        progress: show progress bars on stderr.
        recordings: the files already loaded with these lane settings, in order (they
            are read here otherwise).

    Raises:
        FileNotFoundError / CommonRoadError: naming the bad file, before anything is
            written.
        DatasetError: if a file yields no window at all, or ``out`` holds a dataset
            imported from other files or with other settings.
    """
    window = window or WindowConfig(min_fut_sec=0.4)
    out = Path(out)
    files = [str(f) for f in files]
    if not files:
        raise ValueError("import_commonroad() needs at least one file")
    if recordings is not None and len(recordings) != len(files):
        raise ValueError(f"{len(files)} files but {len(recordings)} recordings")
    recs = (
        list(recordings)
        if recordings is not None
        else [
            load_commonroad(f, num_points=lane_points, max_segment_length=max_segment_length)
            for f in tqdm(files, desc="read commonroad", unit="file", disable=not progress)
        ]
    )
    settings: dict[str, Any] = {
        "files": [_file_record(f) for f in files],
        "window": dataclasses.asdict(window),
        "lane_points": lane_points,
        "max_segment_length": max_segment_length,
    }
    _check_sources(out, settings["files"])
    out.mkdir(parents=True, exist_ok=True)
    done = _existing(out, settings, "commonroad")
    for j, rec in enumerate(recs):
        if j in done:
            continue
        scenes = cut_windows(rec, window)
        if not scenes:
            raise DatasetError(
                f"{files[j]}: recording of {(rec.num_steps - 1) * rec.dt:.1f} s is too short for a "
                f"window of {window.hist_sec} s history + {window.min_fut_sec} s future"
            )
        done[j] = write_shard(
            out / f"shard-{j:05d}.pt",
            _pad(collate(scenes), window),
            {"job": j, "source": os.path.basename(files[j])},
        )
        write_manifest(
            out,
            {
                "kind": "commonroad",
                "settings": settings,
                "planned_shards": len(files),
                "complete": False,
                "shards": [done[k] for k in sorted(done)],
            },
        )
    manifest = {
        "kind": "commonroad",
        "settings": settings,
        "planned_shards": len(files),
        "complete": True,
        "shards": [done[k] for k in sorted(done)],
    }
    write_manifest(out, manifest)
    return manifest


SHARED_WARN = 0.05
"""``import_ngsim`` warns when a training and a held-out recording share more positions."""


def _window_frames(window: WindowConfig, dt: float) -> int:
    """Log frames of the shortest window ``window`` cuts from a log of step ``dt``."""
    fut = (
        window.num_fut
        if window.min_fut_sec is None
        else max(1, round(window.min_fut_sec / window.step_sec))
    )
    return (window.num_hist - 1 + fut) * window.ratio(dt) + 1


def import_ngsim(
    src: str | os.PathLike,
    out: str | os.PathLike,
    window: WindowConfig | None = None,
    *,
    held_out: Sequence[str] = HELD_OUT,
    progress: bool = True,
) -> dict:
    """Import every CommonRoad file of ``src``, de-duplicated and split by recording.

    Writes ``out/train`` and ``out/val`` (:func:`import_commonroad` datasets; by default
    the held-out recordings are :data:`~ctt_rl.data.ngsim.HELD_OUT`) and ``out/split.json``: which
    file went where, the copies dropped (:func:`~ctt_rl.data.ngsim.split_recordings`),
    the recordings too short for one window and the largest share of positions between a
    training and a held-out recording (a warning above :data:`SHARED_WARN`). Resumable as
    :func:`import_commonroad`.

    Args:
        src: a directory of ``.xml`` files.
        out: the output directory.
        window: window cutting (default :data:`IMPORT_WINDOW`).
        held_out: file stems of the held-out recordings.
        progress: show progress bars on stderr.

    Returns:
        The split record (also ``out/split.json``), with the window count of each part.

    Raises:
        FileNotFoundError: ``src`` is not a directory or holds no ``.xml`` file.
        CommonRoadError: naming a file that cannot be read.
    """
    window = window or IMPORT_WINDOW
    src, out = Path(src), Path(out)
    files = sorted(str(f) for f in src.glob("*.xml")) if src.is_dir() else []
    if not files:
        raise FileNotFoundError(f"{src}: no CommonRoad .xml files in this directory")
    recs = {
        f: load_commonroad(f)
        for f in tqdm(files, desc="read commonroad", unit="file", disable=not progress)
    }
    split = split_recordings(files, [recs[f] for f in files], held_out)
    short = [f for f in files if recs[f].num_steps < _window_frames(window, recs[f].dt)]
    overlap, pair = max(
        ((position_overlap(recs[a], recs[b]), [a, b]) for a in split.train for b in split.held_out),
        default=(0.0, []),
    )
    if overlap > SHARED_WARN:
        print(
            f"warning: {' and '.join(pair)} share {overlap:.1%} of their positions: the "
            "held-out recording may overlap the training one in time",
            file=sys.stderr,
        )
    record: dict[str, Any] = {
        "source": str(src),
        "duplicates": [[os.path.basename(a), os.path.basename(b)] for a, b in split.duplicates],
        "too_short": [os.path.basename(f) for f in short],
        "largest_train_held_out_overlap": {
            "fraction": round(overlap, 4),
            "files": [os.path.basename(f) for f in pair],
        },
    }
    for part, chosen in (("train", split.train), ("val", split.held_out)):
        use = [f for f in chosen if f not in short]
        manifest = import_commonroad(
            use, out / part, window, progress=progress, recordings=[recs[f] for f in use]
        )
        record[part] = [os.path.basename(f) for f in use]
        record[f"{part}_windows"] = sum(r["windows"] for r in manifest["shards"])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "split.json", (json.dumps(record, indent=1) + "\n").encode())
    return record


# ---------------------------------------------------------------------------- CLI
def add_generate_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``ctt-rl generate``.

    One per :class:`GenerateConfig` field that has one, ``--duration``
    (:data:`TRAFFIC_OPTIONS`), ``--stride`` (:data:`WINDOW_OPTIONS`), ``--traffic-preset``
    (:data:`~ctt_rl.data.highway.TRAFFIC_PRESETS`, the base the traffic options change),
    and the run's ``--out``, ``--workers`` and ``--quiet``.
    """
    add_options(p, GenerateConfig)
    add_options(p, TrafficConfig, only=TRAFFIC_OPTIONS, overrides=TRAFFIC_OPTIONS)
    add_options(p, WindowConfig, only=("stride_sec",), overrides=WINDOW_OPTIONS)
    p.add_argument(
        "--traffic-preset",
        choices=sorted(TRAFFIC_PRESETS),
        default="default",
        help="the traffic randomisation (ctt_rl.data.highway.TRAFFIC_PRESETS); "
        "'congested' is dense, slow traffic (default: %(default)s)",
    )
    p.add_argument(
        "--out", required=True, type=Path, help="dataset directory (resumes one it started)"
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=min(2, os.cpu_count() or 1),
        help="processes (default: %(default)s)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> GenerateConfig:
    """The :class:`GenerateConfig` of parsed :func:`add_generate_arguments` options.

    Raises:
        ValueError: a duration too short for one window (:class:`GenerateConfig`).
    """
    traffic = config_kwargs(args, TrafficConfig, only=TRAFFIC_OPTIONS, overrides=TRAFFIC_OPTIONS)
    window = config_kwargs(args, WindowConfig, only=("stride_sec",), overrides=WINDOW_OPTIONS)
    return GenerateConfig(
        **config_kwargs(args, GenerateConfig),
        traffic=dataclasses.replace(TRAFFIC_PRESETS[args.traffic_preset], **traffic),
        window=WindowConfig(**window),
    )


def add_import_arguments(p: argparse.ArgumentParser, source: str = "files") -> None:
    """The options of ``ctt-rl import-commonroad`` (and ``import-ngsim``).

    The files (``source="files"``) or a directory (``"src"``), ``--out``, one per
    :data:`WINDOW_OPTIONS` entry and ``--quiet``.
    """
    if source == "files":
        p.add_argument("files", nargs="+", help="CommonRoad scenario XML files")
        out_help = "dataset directory"
    else:
        p.add_argument("src", type=Path, help="a directory of CommonRoad scenario XML files")
        out_help = "output directory: OUT/train, OUT/val (datasets) and OUT/split.json"
    p.add_argument("--out", required=True, type=Path, help=out_help)
    add_options(p, WindowConfig, only=WINDOW_OPTIONS, overrides=WINDOW_OPTIONS)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def import_window_from_args(args: argparse.Namespace) -> WindowConfig:
    """The :class:`WindowConfig` of parsed :func:`add_import_arguments` options.

    :data:`IMPORT_WINDOW` with the options' values.
    """
    kw = config_kwargs(args, WindowConfig, only=WINDOW_OPTIONS, overrides=WINDOW_OPTIONS)
    return dataclasses.replace(IMPORT_WINDOW, **kw)
