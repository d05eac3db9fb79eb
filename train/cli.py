"""The ``ctt-rl`` command line.

Subcommands::

    ctt-rl generate --scenario merge --episodes 20 --out DIR [--seed K] [--workers 2]
    ctt-rl import-commonroad FILE.xml ... --out DIR
    ctt-rl import-ngsim SRC_DIR --out DIR   (de-duplicated, split: DIR/train, DIR/val)
    ctt-rl dataset-stats DIR [--json]
    ctt-rl modes FILE.xml|DIR [--json]
    ctt-rl demo [--out DIR]
    ctt-rl train-ctt --data DIR [DIR ...] [--val DIR ...] --out OUT --steps N [--resume]
    ctt-rl eval-ctt [--ckpt C] --data DIR [DIR ...] [--baseline-ckpt C2] [--json]
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from ctt_rl.argtypes import nonnegative_float, positive_float
from ctt_rl.jsonio import strict_json

__all__ = ["main", "build_parser"]

EXIT_BROKEN_PIPE = 128 + 13
"""Exit status when stdout's reader went away (``ctt-rl modes DIR | head``): what a shell
reports for a program killed by ``SIGPIPE``."""


def _cmd_generate(args: argparse.Namespace) -> int:
    from ctt_rl.train.generate import config_from_args, generate_dataset

    cfg = config_from_args(args)
    t = time.perf_counter()
    manifest = generate_dataset(cfg, args.out, workers=args.workers, progress=not args.quiet)
    wall = time.perf_counter() - t
    windows = sum(r["windows"] for r in manifest["shards"])
    print(
        strict_json(
            {
                "out": str(args.out),
                "scenario": args.scenario,
                "episodes": args.episodes,
                "shards": len(manifest["shards"]),
                "windows": windows,
                "wall_s": round(wall, 2),
            }
        )
    )
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from ctt_rl.train.generate import import_commonroad, import_window_from_args

    window = import_window_from_args(args)
    manifest = import_commonroad(args.files, args.out, window, progress=not args.quiet)
    windows = sum(r["windows"] for r in manifest["shards"])
    print(strict_json({"out": str(args.out), "files": len(args.files), "windows": windows}))
    return 0


def _cmd_import_ngsim(args: argparse.Namespace) -> int:
    from ctt_rl.train.generate import import_ngsim, import_window_from_args

    window = import_window_from_args(args)
    record = import_ngsim(args.src, args.out, window, progress=not args.quiet)
    keys = ("train_windows", "val_windows", "duplicates", "too_short")
    print(strict_json({"out": str(args.out), **{k: record[k] for k in keys}}))
    return 0


def _cmd_stats(args: argparse.Namespace) -> int:
    from ctt_rl.data.dataset import SceneDataset
    from ctt_rl.data.stats import dataset_stats

    ds = SceneDataset(args.dir)
    stats = dataset_stats(ds.iter_shards(), radius=args.radius)
    stats["shards"] = ds.num_shards
    stats["kind"] = ds.manifest.get("kind")
    if args.json:
        print(strict_json(stats))
    else:
        width = max(len(k) for k in stats)
        for k, v in stats.items():
            print(f"{k:<{width}}  {v}")
    return 0


def _load_windows(src: str, stride: float) -> object:
    from ctt_rl.data.dataset import SceneDataset
    from ctt_rl.data.windows import WindowConfig, cut_windows
    from ctt_rl.scene import collate

    if os.path.isdir(src):
        return SceneDataset(src).load_all()
    from ctt_rl.data.commonroad import load_commonroad

    rec = load_commonroad(src)
    scenes = cut_windows(rec, WindowConfig(min_fut_sec=0.4, stride_sec=stride))
    if not scenes:
        raise ValueError(f"{src}: recording too short for any window (1 s history + 0.4 s)")
    return collate(scenes)


def _cmd_modes(args: argparse.Namespace) -> int:
    from ctt_rl.data.stats import window_report

    batch = _load_windows(args.source, args.stride)
    report = {"source": args.source, "windows": window_report(batch, radius=args.radius)}
    if args.json:
        print(strict_json(report))
        return 0
    for w in report["windows"]:
        print(f"t0={w['t0']:.1f}s ego={w['ego']}")
        for a in w["agents"]:
            print(
                f"  agent {a['id']:>6}: final lane {a['final_lane']} (segment {a['final_segment']})"
            )
        for p in w["pairs"]:
            print(f"  pair {p['i']}-{p['j']}: {p['mode']} (theta {p['theta']:+.2f} rad)")
    return 0


def _delegate(module: str) -> Callable[[argparse.Namespace], int]:
    """A command that runs ``ctt_rl.train.<module>.run_from_args`` (imported lazily)."""

    def run(args: argparse.Namespace) -> int:
        return importlib.import_module(f"ctt_rl.train.{module}").run_from_args(args)

    return run


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ctt-rl``."""
    from ctt_rl.train.generate import add_generate_arguments, add_import_arguments

    p = argparse.ArgumentParser(
        prog="ctt-rl",
        description="ctt-rl: the CTT traffic model, its driving environments and the planner "
        "benchmark. `ctt-rl COMMAND --help` for a command's options; `ctt-rl demo` runs the "
        "main job.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    g = sub.add_parser("generate", help="simulate highway-env traffic logs into a dataset")
    add_generate_arguments(g)
    g.set_defaults(fn=_cmd_generate)

    i = sub.add_parser("import-commonroad", help="import CommonRoad XML files as a dataset")
    add_import_arguments(i)
    i.set_defaults(fn=_cmd_import)

    ng = sub.add_parser(
        "import-ngsim",
        help="import a folder of NGSIM CommonRoad files, de-duplicated and split by recording",
    )
    add_import_arguments(ng, source="src")
    ng.set_defaults(fn=_cmd_import_ngsim)

    s = sub.add_parser("dataset-stats", help="scene-mode statistics of a dataset")
    s.add_argument("dir", type=Path, help="a dataset directory")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument(
        "--radius", type=positive_float, default=20.0, help="close-pair radius [m] (default: 20)"
    )
    s.set_defaults(fn=_cmd_stats)

    m = sub.add_parser("modes", help="label the scene modes of a CommonRoad file or dataset")
    m.add_argument("source", help="a CommonRoad XML file or a dataset directory")
    m.add_argument("--json", action="store_true", help="print one JSON object")
    m.add_argument(
        "--radius", type=positive_float, default=20.0, help="close-pair radius [m] (default: 20)"
    )
    m.add_argument(
        "--stride",
        type=nonnegative_float,
        default=1.0,
        help="seconds between the windows cut from an XML file (a dataset keeps its own; "
        "default: 1)",
    )
    m.set_defaults(fn=_cmd_modes)

    from ctt_rl.train.demo import add_arguments as add_demo_arguments

    d = sub.add_parser("demo", help="the main job: planners on merge with CTT traffic, a report")
    add_demo_arguments(d)
    d.set_defaults(fn=_delegate("demo"))

    from ctt_rl.train.eval_ctt import add_eval_arguments
    from ctt_rl.train.train_ctt_config import add_train_arguments

    t = sub.add_parser("train-ctt", help="train the CTT (resumable; torchrun for processes)")
    add_train_arguments(t)
    t.set_defaults(fn=_delegate("train_ctt"))

    e = sub.add_parser("eval-ctt", help="evaluate a CTT checkpoint against the baselines")
    add_eval_arguments(e)
    e.set_defaults(fn=_delegate("eval_ctt"))

    from ctt_rl.train.fit_mask import add_arguments as add_fit_mask_arguments

    fm = sub.add_parser(
        "fit-mask", help="fit the learned mode mask's realisability head to a CTT's decodes"
    )
    add_fit_mask_arguments(fm)
    fm.set_defaults(fn=_delegate("fit_mask"))

    from ctt_rl.train.bench_env import add_arguments as add_bench_arguments
    from ctt_rl.train.render_env import add_arguments as add_render_arguments

    b = sub.add_parser(
        "bench", help="environment throughput vs highway-env; --soak test; --crop comparison"
    )
    add_bench_arguments(b)
    b.set_defaults(fn=_delegate("bench_env"))

    from ctt_rl.train.train_rl_config import add_arguments as add_train_rl_arguments

    rl = sub.add_parser("train-rl", help="train an RL ego policy (SB3; resumable)")
    add_train_rl_arguments(rl)
    rl.set_defaults(fn=_delegate("train_rl"))

    from ctt_rl.train.benchmark_options import add_arguments as add_benchmark_arguments

    bm = sub.add_parser("benchmark", help="mode- vs trajectory-level planners (cached runs)")
    add_benchmark_arguments(bm)
    bm.set_defaults(fn=_delegate("benchmark"))

    r = sub.add_parser("render", help="play one episode with a policy and write a GIF")
    add_render_arguments(r)
    r.set_defaults(fn=_delegate("render_env"))
    return p


def _silence_stdout() -> None:
    """Point stdout's file descriptor at ``/dev/null`` once its reader is gone.

    The interpreter's final flush then raises no second ``BrokenPipeError``.
    """
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation: not a file
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``ctt-rl``; expected errors print one line and exit with status 2.

    A closed stdout (``ctt-rl modes DIR | head``) ends the command quietly with
    :data:`EXIT_BROKEN_PIPE`, as the Python docs recommend for ``SIGPIPE``.
    """
    from ctt_rl.data.dataset import DatasetError
    from ctt_rl.data.recording import RecordingError
    from ctt_rl.language import LanguageError

    args = build_parser().parse_args(argv)
    try:
        rc = int(args.fn(args) or 0)
        sys.stdout.flush()  # a closed pipe fails here, not at the interpreter's exit
        return rc
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except (DatasetError, RecordingError, LanguageError, OSError, ValueError) as e:
        # OSError: a missing file, an --out that is a file, no permission, a full disk
        print(f"ctt-rl {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
