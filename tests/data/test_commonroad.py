"""Tests of the CommonRoad / NGSIM loader on the real files in ``shared/data/commonroad``."""

from __future__ import annotations

import logging
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch

from ctt_rl.data.commonroad import (
    CommonRoadError,
    _read_scenario,
    load_commonroad,
    load_commonroad_many,
)
from ctt_rl.data.recording import Recording, RecordingError
from ctt_rl.geometry import resample_polyline
from ctt_rl.scene import AgentType, LaneRelation

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "commonroad"
FILES = sorted(DATA.glob("*.xml"))
US101 = "USA_US101-1_1_T-1.xml"


@pytest.fixture(scope="module")
def recordings() -> dict[str, Recording]:
    return {f.name: load_commonroad(f) for f in FILES}


@pytest.fixture(scope="module")
def scenarios() -> dict[str, object]:
    """commonroad-io's own view of a few files, to compare against."""
    names = [US101, "USA_US101-24_2_T-1.xml", "USA_Peach-3_1_T-1.xml", "USA_Lanker-1_1_T-1.xml"]
    return {n: _read_scenario(str(DATA / n)) for n in names}


def _segments(rec: Recording, lanelet_id: int) -> np.ndarray:
    """Segment indices of one lanelet in driving order."""
    idx = np.flatnonzero(rec.lane_map.source_id == lanelet_id)
    assert len(idx) > 0
    return idx[np.argsort(rec.lane_map.lane_id[idx])]


def test_every_file_the_data_readme_counts_is_present() -> None:
    # the data set grows over time; its README states how many scenarios it holds
    readme = (DATA / "README.md").read_text()
    stated = re.search(r"(\d+) CommonRoad XML scenarios", readme)
    assert stated is not None
    assert len(FILES) == int(stated.group(1)) >= 16


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_every_file_loads(recordings: dict[str, Recording], path: Path) -> None:
    rec = recordings[path.name]
    assert isinstance(rec, Recording)
    assert rec.num_vehicles > 0 and rec.num_steps > 0 and rec.lane_map.num_segments > 0
    assert rec.name == str(path)
    assert rec.ego is None
    assert rec.dt == pytest.approx(0.1)
    assert rec.valid.any(axis=1).all()  # every obstacle has at least one state
    for arr in (rec.xy[rec.valid], rec.heading[rec.valid], rec.speed[rec.valid]):
        assert np.isfinite(arr).all()
    assert (rec.speed[rec.valid] >= 0).all()
    assert ((rec.length > 2.0) & (rec.length < 20.0)).all()
    assert ((rec.width > 1.0) & (rec.width < 3.5)).all()
    assert (rec.agent_type == int(AgentType.VEHICLE)).all()  # NGSIM: cars only
    assert len(set(rec.agent_id.tolist())) == rec.num_vehicles
    lm = rec.lane_map
    assert lm.points.shape[1:] == (20, 2)
    assert ((lm.width > 2.0) & (lm.width < 7.0)).all()
    assert set(lm.source_names) == set(lm.source_id.tolist())
    assert all(lm.source_names[s] == f"lanelet {s}" for s in lm.source_names)
    seg_len = np.linalg.norm(np.diff(lm.points, axis=1), axis=2).sum(1)
    assert (seg_len <= 50.0 + 1e-6).all()


def test_tracks_match_commonroad(recordings: dict[str, Recording], scenarios: dict) -> None:
    rec, sc = recordings[US101], scenarios[US101]
    rec_file = load_commonroad(DATA / US101, speed_source="file")
    np.testing.assert_array_equal(rec_file.xy, rec.xy)
    obstacles = sc.dynamic_obstacles
    assert rec.agent_id.tolist() == [o.obstacle_id for o in obstacles]
    last = max(s.time_step for o in obstacles for s in o.prediction.trajectory.state_list)
    assert rec.num_steps == last + 1
    for i, o in enumerate(obstacles):
        assert rec.length[i] == pytest.approx(o.obstacle_shape.length)
        assert rec.width[i] == pytest.approx(o.obstacle_shape.width)
        for s in [o.initial_state, *o.prediction.trajectory.state_list]:
            t = s.time_step
            assert rec.valid[i, t]
            np.testing.assert_allclose(rec.xy[i, t], s.position)
            assert rec.heading[i, t] == pytest.approx(s.orientation)
            assert rec_file.speed[i, t] == pytest.approx(s.velocity)
        assert rec.valid[i].sum() == 1 + len(o.prediction.trajectory.state_list)


@pytest.mark.parametrize("name", [US101, "USA_US101-24_2_T-1.xml", "USA_Lanker-1_1_T-1.xml"])
def test_centreline_is_mean_of_bounds(
    recordings: dict[str, Recording], scenarios: dict, name: str
) -> None:
    rec, sc = recordings[name], scenarios[name]
    lm = rec.lane_map
    assert sorted(lm.source_names) == sorted(ll.lanelet_id for ll in sc.lanelet_network.lanelets)
    for ll in sc.lanelet_network.lanelets:
        segs = _segments(rec, ll.lanelet_id)
        left, right = np.asarray(ll.left_vertices), np.asarray(ll.right_vertices)
        np.testing.assert_allclose(lm.points[segs[0], 0], 0.5 * (left[0] + right[0]))
        np.testing.assert_allclose(lm.points[segs[-1], -1], 0.5 * (left[-1] + right[-1]))
        width = np.linalg.norm(left - right, axis=1).mean()
        assert lm.width[segs] == pytest.approx(np.full(len(segs), width))


def test_short_lanelet_is_resampled_mean_polyline(
    recordings: dict[str, Recording], scenarios: dict
) -> None:
    name = "USA_Lanker-1_1_T-1.xml"
    rec, sc = recordings[name], scenarios[name]
    lm = rec.lane_map
    # a lanelet short enough to be a single segment is the resampled mean polyline
    short = [ll for ll in sc.lanelet_network.lanelets if len(_segments(rec, ll.lanelet_id)) == 1]
    assert short
    ll = short[0]
    mean = 0.5 * (np.asarray(ll.left_vertices) + np.asarray(ll.right_vertices))
    want = resample_polyline(torch.as_tensor(mean), 20).numpy()
    np.testing.assert_allclose(lm.points[_segments(rec, ll.lanelet_id)[0]], want, atol=1e-9)


@pytest.mark.parametrize("name", ["USA_US101-24_2_T-1.xml", "USA_Lanker-1_1_T-1.xml"])
def test_successor_is_next(recordings: dict[str, Recording], scenarios: dict, name: str) -> None:
    rec, sc = recordings[name], scenarios[name]
    rel = rec.lane_map.relation
    pairs = 0
    for ll in sc.lanelet_network.lanelets:
        for succ in ll.successor:
            a, b = _segments(rec, ll.lanelet_id)[-1], _segments(rec, succ)[0]
            assert rel[a, b] == LaneRelation.NEXT
            assert rel[b, a] == LaneRelation.PREVIOUS
            gap = np.linalg.norm(rec.lane_map.points[a, -1] - rec.lane_map.points[b, 0])
            assert gap < 1.0
            pairs += 1
    assert pairs > 0
    # consecutive pieces of one long lanelet are chained too
    long = [s for s in set(rec.lane_map.source_id.tolist()) if len(_segments(rec, s)) > 1]
    assert long
    segs = _segments(rec, long[0])
    assert all(rel[a, b] == LaneRelation.NEXT for a, b in zip(segs[:-1], segs[1:], strict=True))


@pytest.mark.parametrize("name", [US101, "USA_US101-24_2_T-1.xml"])
def test_adjacency_is_left_right(recordings: dict[str, Recording], scenarios: dict, name: str):
    rec, sc = recordings[name], scenarios[name]
    lm = rec.lane_map
    pairs = 0
    for ll in sc.lanelet_network.lanelets:
        if ll.adj_left is None or not ll.adj_left_same_direction:
            continue
        a, b = _segments(rec, ll.lanelet_id), _segments(rec, ll.adj_left)
        block = lm.relation[np.ix_(a, b)]
        assert (block == LaneRelation.LEFT).any()
        assert (lm.relation[np.ix_(b, a)] == LaneRelation.RIGHT).any()
        assert set(np.unique(block).tolist()) <= {LaneRelation.NONE, LaneRelation.LEFT}
        # LEFT is the counterclockwise side of the driving direction
        i, j = np.argwhere(block == LaneRelation.LEFT)[0]
        p, q = lm.points[a[i]], lm.points[b[j]]
        d = p[-1] - p[0]
        off = q[len(q) // 2] - p[len(p) // 2]
        assert d[0] * off[1] - d[1] * off[0] > 0
        pairs += 1
    assert pairs > 0


def test_opposite_direction_neighbours_are_not_linked(
    recordings: dict[str, Recording], scenarios: dict
) -> None:
    name = "USA_Peach-3_1_T-1.xml"
    rec, sc = recordings[name], scenarios[name]
    lm = rec.lane_map
    same = set()
    for ll in sc.lanelet_network.lanelets:
        if ll.adj_left is not None and ll.adj_left_same_direction:
            same |= {(ll.lanelet_id, ll.adj_left), (ll.adj_left, ll.lanelet_id)}
        if ll.adj_right is not None and ll.adj_right_same_direction:
            same |= {(ll.lanelet_id, ll.adj_right), (ll.adj_right, ll.lanelet_id)}
    checked = 0
    for ll in sc.lanelet_network.lanelets:
        sides = (
            (ll.adj_left, ll.adj_left_same_direction),
            (ll.adj_right, ll.adj_right_same_direction),
        )
        for other, same_direction in sides:
            if other is None or same_direction or (ll.lanelet_id, other) in same:
                continue
            block = lm.relation[np.ix_(_segments(rec, ll.lanelet_id), _segments(rec, other))]
            assert not np.isin(block, [LaneRelation.LEFT, LaneRelation.RIGHT]).any()
            checked += 1
    assert checked > 0


@pytest.mark.parametrize("path", [f for f in FILES if "US101" in f.name], ids=lambda f: f.stem)
def test_us101_speeds_plausible(recordings: dict[str, Recording], path: Path) -> None:
    rec = recordings[path.name]
    speed = rec.speed[rec.valid]
    assert 2.0 < np.median(speed) < 40.0
    assert speed.max() < 45.0
    # The default speeds follow the positions' motion. (In most of these files the
    # recorded velocity is 15-25 % above the displacement rate, a quirk of the data;
    # speed_source="file" keeps it, and is still the right unit.)
    both = rec.valid[:, 1:] & rec.valid[:, :-1]
    fd = np.linalg.norm(np.diff(rec.xy, axis=1), axis=2)[both] / rec.dt
    assert 0.95 < np.median(fd) / np.median(rec.speed[:, 1:][both]) < 1.05
    rec_file = load_commonroad(path, speed_source="file")
    assert 0.65 < np.median(fd) / np.median(rec_file.speed[:, 1:][both]) < 1.1


def test_speed_from_positions_when_file_has_none(tmp_path: Path) -> None:
    tree = ET.parse(DATA / US101)
    for state in [*tree.iter("state"), *tree.iter("initialState")]:
        for v in state.findall("velocity"):
            state.remove(v)
    path = tmp_path / "no_velocity.xml"
    tree.write(path)
    ref = load_commonroad(DATA / US101, speed_source="file")
    rec = load_commonroad(path, speed_source="file")
    np.testing.assert_array_equal(rec.valid, ref.valid)
    np.testing.assert_allclose(rec.xy, ref.xy)
    m = rec.valid.copy()
    m[:, 0] = False  # commonroad-io fills a missing initial velocity with 0
    err = np.abs(rec.speed - ref.speed)[m]
    assert np.median(err) < 1.0 and err.max() < 2.0


def test_loading_is_silent(capfd: pytest.CaptureFixture[str], caplog) -> None:
    caplog.set_level(logging.DEBUG)
    level = logging.getLogger("commonroad").level
    # these two make commonroad-io log deprecation notices for old successor tags
    load_commonroad_many([DATA / "USA_Peach-3_1_T-1.xml", DATA / "USA_Lanker-1_3_T-1.xml"])
    out, err = capfd.readouterr()
    assert out == ""
    assert err == ""
    assert not [r for r in caplog.records if r.name.startswith("commonroad")]
    assert logging.getLogger("commonroad").level == level


def test_load_many_keeps_order_and_options() -> None:
    paths = [str(DATA / "USA_US101-5_1_T-1.xml"), DATA / US101]
    recs = load_commonroad_many(paths, num_points=7, max_segment_length=20.0)
    assert [r.name for r in recs] == [str(p) for p in paths]
    for r in recs:
        assert r.lane_map.points.shape[1:] == (7, 2)
        seg_len = np.linalg.norm(np.diff(r.lane_map.points, axis=1), axis=2).sum(1)
        assert (seg_len <= 20.0 + 1e-6).all()
    assert load_commonroad_many([]) == []


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.xml"
    with pytest.raises(FileNotFoundError, match="nope.xml") as info:
        load_commonroad(path)
    assert str(path) in str(info.value)


def _assert_unreadable(path: Path) -> None:
    with pytest.raises(CommonRoadError) as info:
        load_commonroad(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: not a readable CommonRoad scenario (")
    assert isinstance(info.value, RecordingError)
    assert info.value.__cause__ is not None


def test_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "truncated.xml"
    path.write_bytes((DATA / US101).read_bytes()[:2000])
    _assert_unreadable(path)


def test_not_xml(tmp_path: Path) -> None:
    path = tmp_path / "garbage.xml"
    path.write_text("this is not XML at all\n")
    _assert_unreadable(path)


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.xml"
    path.write_bytes(b"")
    _assert_unreadable(path)


def test_xml_of_the_wrong_kind(tmp_path: Path) -> None:
    path = tmp_path / "other.xml"
    path.write_text('<?xml version="1.0"?>\n<osm version="0.6"><node id="1"/></osm>\n')
    _assert_unreadable(path)


@pytest.mark.parametrize(
    ("tags", "message"),
    [
        (["dynamicObstacle"], "no dynamic obstacles"),
        (["lanelet", "planningProblem"], "no lanelets"),
    ],
)
def test_scenario_without_content(tmp_path: Path, tags: list[str], message: str) -> None:
    tree = ET.parse(DATA / US101)
    root = tree.getroot()
    for tag in tags:
        for el in root.findall(tag):
            root.remove(el)
    path = tmp_path / "stripped.xml"
    tree.write(path)
    with pytest.raises(CommonRoadError, match=message) as info:
        load_commonroad(path)
    assert str(path) in str(info.value)
