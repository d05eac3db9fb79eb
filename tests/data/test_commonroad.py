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
    _float,
    _position,
    _read_scenario,
    _tracks,
    load_commonroad,
    load_commonroad_many,
)
from ctt_rl.data.recording import Recording, RecordingError, build_lane_map, resample_recording
from ctt_rl.data.windows import WindowConfig, cut_windows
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


# --- patterns met on public CommonRoad files -------------------------------------------


def _sub(parent: ET.Element, tag: str, text: float | str | None = None) -> ET.Element:
    el = ET.SubElement(parent, tag)
    if text is not None:
        el.text = str(text)
    return el


def _xy_node(parent: ET.Element, tag: str, x: float, y: float) -> None:
    node = _sub(parent, tag)
    _sub(node, "x", repr(x))
    _sub(node, "y", repr(y))


def _to_interval(node: ET.Element, half: float) -> None:
    """Rewrite ``<exact>v</exact>`` into ``<intervalStart>v-half</…><intervalEnd>v+half</…>``."""
    exact = node.find("exact")
    value = float(exact.text)
    node.remove(exact)
    _sub(node, "intervalStart", repr(value - half))
    _sub(node, "intervalEnd", repr(value + half))


def _states_of(root: ET.Element) -> list[ET.Element]:
    return [*root.iter("initialState"), *root.iter("state")]


@pytest.mark.parametrize("form", ["rectangle", "circle", "polygon"])
def test_uncertain_positions_load_as_centres(tmp_path: Path, form: str) -> None:
    # every position becomes a shape centred on the recorded point, every velocity and
    # orientation a symmetric interval around the recorded value
    tree = ET.parse(DATA / US101)
    for state in _states_of(tree.getroot()):
        pos = state.find("position")
        point = pos.find("point")
        x, y = float(point.find("x").text), float(point.find("y").text)
        pos.remove(point)
        shape = _sub(pos, form)
        if form == "rectangle":
            _sub(shape, "length", 2.0)
            _sub(shape, "width", 1.0)
            _sub(shape, "orientation", 0.3)
            _xy_node(shape, "center", x, y)
        elif form == "circle":
            _sub(shape, "radius", 0.5)
            _xy_node(shape, "center", x, y)
        else:
            for dx, dy in [(-1.0, -0.5), (1.0, -0.5), (1.0, 0.5), (-1.0, 0.5)]:
                _xy_node(shape, "point", x + dx, y + dy)
        _to_interval(state.find("velocity"), 1.0)
        _to_interval(state.find("orientation"), 0.1)
    path = tmp_path / f"uncertain_{form}.xml"
    tree.write(path)
    # commonroad-io really reads these as occupancies and intervals
    state = _read_scenario(str(path)).dynamic_obstacles[0].prediction.trajectory.state_list[0]
    assert type(state.position).__name__.endswith("Occupancy")
    assert type(state.velocity).__name__ == "Interval"
    ref = load_commonroad(DATA / US101, speed_source="file")
    rec = load_commonroad(path, speed_source="file")
    np.testing.assert_array_equal(rec.valid, ref.valid)
    np.testing.assert_allclose(rec.xy, ref.xy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec.heading, ref.heading, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.speed, ref.speed, rtol=0, atol=1e-9)


def test_position_and_scalar_forms_of_commonroad_io() -> None:
    # forms the XML reader does not produce but commonroad-io's classes allow
    import shapely
    from commonroad.common.util import AngleInterval, Interval
    from commonroad.geometry.occupancy.circle_occupancy import CircleOccupancy
    from commonroad.geometry.occupancy.occupancy_group import OccupancyGroup
    from commonroad.geometry.occupancy.polygon_occupancy import PolygonOccupancy
    from commonroad.geometry.occupancy.rect_occupancy import RectOccupancy
    from commonroad.scenario.state import KSState

    def rect(cx: float) -> RectOccupancy:
        return RectOccupancy(
            rect_center=shapely.Point(cx, 1.0), width=1.0, length=2.0, orientation=0.5
        )

    square = shapely.Polygon([(0, 0), (2, 0), (2, 4), (0, 4)])
    cases = [
        (shapely.Point(1.5, -2.0), [1.5, -2.0]),
        (shapely.Point(1.5, -2.0, 7.0), [1.5, -2.0]),
        (square, [1.0, 2.0]),
        (rect(3.0), [3.0, 1.0]),
        (CircleOccupancy(radius=2.0, circle_center=shapely.Point(-1.0, 4.0)), [-1.0, 4.0]),
        (PolygonOccupancy(polygon=square), [1.0, 2.0]),
        (OccupancyGroup((rect(0.0), rect(10.0))), [5.0, 1.0]),
        (np.array([4.0, 5.0, 6.0]), [4.0, 5.0]),
    ]
    for pos, want in cases:
        state = KSState(time_step=3, position=pos)
        np.testing.assert_allclose(_position(state), want, atol=1e-12, err_msg=repr(pos))
    state = KSState(
        time_step=3,
        position=np.zeros(2),
        velocity=Interval(3.0, 5.0),
        orientation=AngleInterval(-0.25, 0.75),
        steering_angle=1.5,
    )
    assert _float(state, "velocity") == 4.0
    assert _float(state, "orientation") == 0.25
    assert _float(state, "steering_angle") == 1.5
    assert _float(state, "yaw_rate") is None
    with pytest.raises(TypeError, match="str"):
        _position(KSState(time_step=3, position="somewhere"))
    with pytest.raises(ValueError, match=r"\(4,\)"):
        _position(KSState(time_step=3, position=np.zeros(4)))


def test_unreadable_state_position_names_file_and_obstacle() -> None:
    scenario = _read_scenario(str(DATA / US101))
    obstacle = scenario.dynamic_obstacles[1]
    obstacle.prediction.trajectory.state_list[5].position = "somewhere"
    with pytest.raises(CommonRoadError, match="position") as info:
        _tracks(scenario, "some/file.xml")
    msg = str(info.value)
    assert msg.startswith("some/file.xml: ")
    assert f"obstacle {obstacle.obstacle_id}" in msg


def _quarter_second_file(tmp_path: Path) -> Path:
    """US101 at every other step (0.2 s apart), relabelled as a 0.25 s log."""
    tree = ET.parse(DATA / US101)
    root = tree.getroot()
    root.set("timeStepSize", "0.25")
    for traj in root.iter("trajectory"):
        for state in traj.findall("state"):
            t = int(state.find("time").find("exact").text)
            if t % 2:
                traj.remove(state)
            else:
                state.find("time").find("exact").text = str(t // 2)
    path = tmp_path / "dt_025.xml"
    tree.write(path)
    return path


def test_log_at_quarter_second_is_resampled_to_tenth(tmp_path: Path) -> None:
    path = _quarter_second_file(tmp_path)
    raw = load_commonroad(path, target_dt=None)
    assert raw.dt == 0.25 and raw.num_steps == 31
    rec = load_commonroad(path)
    assert rec.dt == 0.1
    assert rec.num_steps == 76  # 7.5 s
    assert rec.name == str(path)
    # steps on the file's grid (every 0.5 s) are the file's samples, bit for bit
    for name in ("xy", "heading", "speed", "valid"):
        np.testing.assert_array_equal(getattr(rec, name)[:, ::5], getattr(raw, name)[:, ::2])
    # t = 0.1 s lies 0.4 of the way from the sample at 0 s to the one at 0.25 s, and
    # t = 0.2 s 0.8 of the way; t = 0.3 s 0.2 of the way from 0.25 s to 0.5 s
    for k, (i, w) in {1: (0, 0.4), 2: (0, 0.8), 3: (1, 0.2), 4: (1, 0.6)}.items():
        want = (1 - w) * raw.xy[:, i] + w * raw.xy[:, i + 1]
        np.testing.assert_allclose(rec.xy[:, k], want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            rec.speed[:, k], (1 - w) * raw.speed[:, i] + w * raw.speed[:, i + 1], atol=1e-12
        )
    assert rec.valid.all() and raw.valid.all()
    # every 0.5 s of the resampled log is every 0.4 s of the original (every 2nd step kept)
    np.testing.assert_array_equal(rec.xy[:, ::5], load_commonroad(DATA / US101).xy[:, ::4])
    # windows can be cut; without resampling the step does not fit and the file is named
    cfg = WindowConfig(min_fut_sec=0.4)
    scenes = cut_windows(rec, cfg)
    assert scenes
    assert all(sc.dt == pytest.approx(0.2) for sc in scenes)
    np.testing.assert_allclose(scenes[0].agent_xy[0, 0].numpy(), rec.xy[0, 0], rtol=1e-6)
    with pytest.raises(RecordingError, match="not a multiple of the log dt=0.25") as info:
        cut_windows(raw, cfg)
    assert str(info.value).startswith(f"{path}: ")


def test_tenth_second_files_are_not_resampled() -> None:
    rec = load_commonroad(DATA / US101)
    raw = load_commonroad(DATA / US101, target_dt=None)
    for name in ("xy", "heading", "speed", "valid", "length", "agent_id"):
        np.testing.assert_array_equal(getattr(rec, name), getattr(raw, name))
    assert rec.dt == raw.dt == 0.1
    with pytest.raises(ValueError, match="target_dt"):
        load_commonroad(DATA / US101, target_dt=0.0)


def test_ratio_error_names_the_recording() -> None:
    with pytest.raises(RecordingError, match=r"^x/y\.xml: step_sec=0\.2 is not a multiple"):
        WindowConfig().ratio(0.25, name="x/y.xml")
    assert WindowConfig().ratio(0.1, name="x/y.xml") == 2


def _line_recording(dt: float) -> Recording:
    lane_map = build_lane_map([np.array([[0.0, 0.0], [100.0, 0.0]])], [3.5], [1], [])
    xy = np.zeros((2, 5, 2))
    xy[:, :, 0] = [[0.0, 2.0, 4.0, 8.0, 10.0], [1.0, 1.0, 1.0, 1.0, 1.0]]
    heading = np.array([[0.0, 0.2, 0.4, 0.6, 0.8], [3.0, -3.0, -2.0, 2.0, 0.0]])
    speed = np.array([[10.0, 10.0, 20.0, 20.0, 10.0], [0.0, 1.0, 2.0, 3.0, 4.0]])
    valid = np.array([[True] * 5, [True, True, False, True, True]])
    return Recording(
        xy=xy,
        heading=heading,
        speed=speed,
        valid=valid,
        length=np.array([4.0, 5.0]),
        width=np.array([2.0, 2.0]),
        agent_type=np.zeros(2, dtype=np.int64),
        agent_id=np.array([7, 8]),
        dt=dt,
        lane_map=lane_map,
        name="synthetic",
        crash_step=np.array([-1, 3]),
    )


def test_resample_recording_interpolates_linearly_and_on_the_circle() -> None:
    rec = _line_recording(0.2)
    out = resample_recording(rec, 0.1)
    assert out.dt == 0.1 and out.num_steps == 9 and out.name == "synthetic"
    # even steps are the log's own samples, odd ones the midpoints of their neighbours
    np.testing.assert_array_equal(out.xy[0, ::2], rec.xy[0])
    np.testing.assert_allclose(out.xy[0, 1::2, 0], [1.0, 3.0, 6.0, 9.0])
    np.testing.assert_allclose(out.speed[0, 1::2], [10.0, 15.0, 20.0, 15.0])
    np.testing.assert_allclose(out.heading[0, 1::2], [0.1, 0.3, 0.5, 0.7])
    # 3.0 -> -3.0 rad turns the short way, through pi
    assert abs(np.cos(out.heading[1, 1]) - -1.0) < 1e-12
    assert abs(np.sin(out.heading[1, 1])) < 1e-12
    # a step is valid only where both neighbouring samples are
    assert out.valid[0].all()
    assert out.valid[1].tolist() == [True, True, True, False, False, False, True, True, True]
    assert (out.xy[1, 3:6] == 0).all() and (out.heading[1, 3:6] == 0).all()
    assert out.crash_step.tolist() == [-1, 6]
    np.testing.assert_array_equal(out.agent_id, rec.agent_id)
    assert out.lane_map is rec.lane_map
    assert resample_recording(rec, 0.2) is rec
    # down to a coarser step keeps the samples that fall on it
    coarse = resample_recording(rec, 0.4)
    assert coarse.num_steps == 3
    np.testing.assert_array_equal(coarse.xy[0], rec.xy[0, ::2])
    assert coarse.valid[1].tolist() == [True, False, True]
    with pytest.raises(RecordingError, match="synthetic"):
        resample_recording(rec, -0.1)


def test_obstacles_with_one_state_each_are_refused(tmp_path: Path) -> None:
    tree = ET.parse(DATA / US101)
    for obstacle in tree.getroot().iter("dynamicObstacle"):
        for traj in obstacle.findall("trajectory"):
            obstacle.remove(traj)
    path = tmp_path / "initial_states_only.xml"
    tree.write(path)
    with pytest.raises(CommonRoadError, match="one state each") as info:
        load_commonroad(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    assert "no trajectory" in msg


def test_some_obstacles_with_one_state_still_load(tmp_path: Path) -> None:
    tree = ET.parse(DATA / US101)
    first = next(tree.getroot().iter("dynamicObstacle"))
    first.remove(first.find("trajectory"))
    path = tmp_path / "one_static.xml"
    tree.write(path)
    ref = load_commonroad(DATA / US101)
    rec = load_commonroad(path)
    assert rec.valid[0].tolist() == [True] + [False] * (rec.num_steps - 1)
    np.testing.assert_array_equal(rec.xy[0, 0], ref.xy[0, 0])
    assert rec.speed[0, 0] == 0.0  # one state: no motion
    np.testing.assert_array_equal(rec.valid[1:], ref.valid[1:])
    np.testing.assert_array_equal(rec.xy[1:], ref.xy[1:])


def test_three_dimensional_bounds_drop_z(tmp_path: Path) -> None:
    tree = ET.parse(DATA / US101)
    root = tree.getroot()
    for lanelet in root.findall("lanelet"):
        for side in ("leftBound", "rightBound"):
            for k, point in enumerate(lanelet.find(side).findall("point")):
                _sub(point, "z", 12.5 + 0.01 * k)
    # (commonroad-io 2026.1 cannot read a state position with a z: "too many values to
    # unpack"; a (3,) position object is covered by the direct _position test)
    path = tmp_path / "with_z.xml"
    tree.write(path)
    lanelet = _read_scenario(str(path)).lanelet_network.lanelets[0]
    assert np.asarray(lanelet.left_vertices).shape[1] == 3  # commonroad-io keeps z
    ref, rec = load_commonroad(DATA / US101), load_commonroad(path)
    for name in ("points", "width", "lane_id", "source_id", "relation"):
        np.testing.assert_array_equal(getattr(rec.lane_map, name), getattr(ref.lane_map, name))
    assert rec.lane_map.source_names == ref.lane_map.source_names
    np.testing.assert_array_equal(rec.xy, ref.xy)
    np.testing.assert_array_equal(rec.valid, ref.valid)


def test_non_finite_bound_names_file_and_lanelet(tmp_path: Path) -> None:
    tree = ET.parse(DATA / US101)
    lanelet = tree.getroot().find("lanelet")
    lanelet.find("rightBound").findall("point")[2].find("y").text = "nan"
    path = tmp_path / "nan_bound.xml"
    tree.write(path)
    with pytest.raises(CommonRoadError) as info:
        load_commonroad(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: lanelet {lanelet.get('id')}: right bound")
    assert "non-finite" in msg


def test_recording_check_failure_names_file(tmp_path: Path) -> None:
    tree = ET.parse(DATA / US101)
    state = next(tree.getroot().iter("state"))
    state.find("position").find("point").find("x").text = "inf"
    path = tmp_path / "inf_state.xml"
    tree.write(path)
    with pytest.raises(CommonRoadError, match="non-finite xy") as info:
        load_commonroad(path)
    assert str(info.value).startswith(f"{path}: ")
