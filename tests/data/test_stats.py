"""``ctt_rl.data.stats.window_report`` on real NGSIM windows: final-lane labels against
commonroad-io's own lanelet lookup, close pairs of every homotopy class."""

from pathlib import Path

import pytest

from ctt_rl.data.commonroad import _read_scenario, load_commonroad
from ctt_rl.data.stats import window_report
from ctt_rl.data.windows import WindowConfig, cut_windows
from ctt_rl.scene import collate

FILE = Path(__file__).resolve().parents[2].parent / "shared/data/commonroad/USA_US101-24_2_T-1.xml"


@pytest.fixture(scope="module")
def report():
    rec = load_commonroad(FILE)
    return rec, window_report(collate(cut_windows(rec, WindowConfig(min_fut_sec=0.6))))


def test_final_lanes_match_commonroad_point_in_lanelet(report):
    rec, windows = report
    net = _read_scenario(str(FILE)).lanelet_network
    row = {int(a): k for k, a in enumerate(rec.agent_id)}
    same = succ = total = 0
    for w in windows:
        c = round(w["t0"] / rec.dt)
        for a in w["agents"]:
            k = row[a["id"]]
            steps = [s for s in range(c + 40, c, -2) if s < rec.num_steps and rec.valid[k, s]]
            if not steps or a["final_lane"] is None:
                continue
            found = net.find_lanelet_by_position([rec.xy[k, steps[0]]])[0]
            total += 1
            if a["final_lane"] in found:
                same += 1
            else:
                # at a lanelet boundary the agent is ON both; the successor may win
                succ += any(a["final_lane"] in net.find_lanelet_by_id(f).successor for f in found)
    assert total > 150
    assert same / total > 0.9
    assert same + succ == total


def test_close_pairs_have_all_homotopy_classes(report):
    _, windows = report
    modes = {p["mode"] for w in windows for p in w["pairs"]}
    assert modes == {"S", "CW", "CCW"}
    for w in windows:
        for p in w["pairs"]:
            assert (p["mode"] == "S") == (abs(p["theta"]) < 0.5236)
