"""The NGSIM recordings' training / held-out split, by recording, after de-duplication.

Some files of ``shared/data/commonroad`` carry the same recording twice under two
names. Two recordings are copies when almost all of their positions coincide to
0.1 m (:func:`position_overlap`); the copy whose name sorts later is dropped. The
held-out recordings (:data:`HELD_OUT`) are whole files, so no window of a held-out
recording, nor of a copy of one, is ever trained on.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ctt_rl.data.recording import Recording

__all__ = ["DUPLICATE_OVERLAP", "HELD_OUT", "NgsimSplit", "position_overlap", "split_recordings"]

HELD_OUT: tuple[str, ...] = (
    "USA_US101-24_2_T-1",
    "USA_US101-15_1_T-1",
    "USA_US101-23_1_T-1",
    "USA_Lanker-1_4_T-1",
    "USA_Peach-4_8_T-1",
    "USA_Peach-2_1_T-1",
)
"""Held-out recordings (file stems): 3 US-101 freeway, 1 Lankershim and 2 Peachtree
arterial recordings, 373 windows at a 0.5 s stride and 4 egos per frame (the other 20
distinct recordings give 876)."""

DUPLICATE_OVERLAP = 0.95
"""Two recordings are copies when this fraction of the smaller one's positions (rounded
to 0.1 m) is also in the other's. Distinct NGSIM recordings share at most 5 %."""


def _positions(rec: Recording) -> set[tuple[int, int]]:
    """The recording's valid positions rounded to 0.1 m, as a set of integer pairs."""
    xy = np.round(rec.xy[rec.valid] * 10.0).astype(np.int64)
    return set(map(tuple, xy.tolist()))


def position_overlap(a: Recording, b: Recording) -> float:
    """Fraction of the smaller recording's positions (to 0.1 m) found in the other's.

    Returns:
        In ``[0, 1]``; ``0`` when either has no valid position.
    """
    pa, pb = _positions(a), _positions(b)
    if not pa or not pb:
        return 0.0
    return len(pa & pb) / min(len(pa), len(pb))


@dataclass(frozen=True)
class NgsimSplit:
    """File paths of each part of the split.

    Attributes:
        train: the training recordings.
        held_out: the held-out recordings (:data:`HELD_OUT` that are present).
        duplicates: ``(dropped, kept)`` pairs of copies (the dropped one is in neither part).
    """

    train: tuple[str, ...]
    held_out: tuple[str, ...]
    duplicates: tuple[tuple[str, str], ...]


def _stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def split_recordings(
    paths: Sequence[str],
    recordings: Sequence[Recording],
    held_out: Sequence[str] = HELD_OUT,
    overlap: float = DUPLICATE_OVERLAP,
) -> NgsimSplit:
    """De-duplicate recordings by content and split them by recording.

    Files are taken in sorted name order; a file that is a copy of an earlier one is
    dropped. A copy of a held-out recording is held out in its place if the held-out
    name is the one dropped, so the held-out set never loses a recording to a copy.

    Args:
        paths: the files, one per recording.
        recordings: the loaded recordings, in the order of ``paths``.
        held_out: file stems of the held-out recordings.
        overlap: the copy threshold (:func:`position_overlap`).

    Returns:
        :class:`NgsimSplit` of the paths.

    Raises:
        ValueError: ``paths`` and ``recordings`` differ in length, or a held-out name
            is not among the files.
    """
    if len(paths) != len(recordings):
        raise ValueError(f"{len(paths)} paths but {len(recordings)} recordings")
    stems = [_stem(p) for p in paths]
    missing = sorted(set(held_out) - set(stems))
    if missing:
        raise ValueError(f"held-out recordings not among the files: {', '.join(missing)}")
    order = sorted(range(len(paths)), key=lambda i: stems[i])
    kept: list[int] = []
    dups: list[tuple[str, str]] = []
    hold = set(held_out)
    for i in order:
        twin = next(
            (k for k in kept if position_overlap(recordings[i], recordings[k]) >= overlap), None
        )
        if twin is None:
            kept.append(i)
            continue
        if stems[i] in hold and stems[twin] not in hold:  # keep the held-out name
            kept[kept.index(twin)] = i
            dups.append((paths[twin], paths[i]))
        else:
            dups.append((paths[i], paths[twin]))
    train = tuple(paths[i] for i in kept if stems[i] not in hold)
    test = tuple(paths[i] for i in kept if stems[i] in hold)
    return NgsimSplit(train=train, held_out=test, duplicates=tuple(dups))
