"""The CommonRoad importer on the patterns met in public files that are not on this disk.

Each failing pattern (uncertain positions and interval velocities, a 0.25 s log, obstacles
with a single state, 3-D lanelet bounds, bad values) is built in the test from a real
NGSIM file of ``shared/data/commonroad``; each must load, or fail with an error that names
its file.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from ctt_rl.data.commonroad import (
    CommonRoadError,
    _float,
    _position,
    _read_scenario,
    _tracks,
    load_commonroad,
)
from ctt_rl.data.recording import Recording, RecordingError, build_lane_map, resample_recording
from ctt_rl.data.windows import WindowConfig, cut_windows

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "commonroad"
US101 = "USA_US101-1_1_T-1.xml"


def _load_error(path: Path, match: str) -> str:
    """The message of the :class:`CommonRoadError` loading ``path`` raises; it starts with it."""
    with pytest.raises(CommonRoadError, match=match) as info:
        load_commonroad(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    return msg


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
    assert "no trajectory" in _load_error(path, "one state each")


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
    msg = _load_error(path, "non-finite")
    assert msg.startswith(f"{path}: lanelet {lanelet.get('id')}: right bound")


def test_recording_check_failure_names_file(tmp_path: Path) -> None:
    tree = ET.parse(DATA / US101)
    state = next(tree.getroot().iter("state"))
    state.find("position").find("point").find("x").text = "inf"
    path = tmp_path / "inf_state.xml"
    tree.write(path)
    _load_error(path, "non-finite xy")
