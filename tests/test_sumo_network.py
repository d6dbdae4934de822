"""Generated SUMO highways: validation of impossible configs and the geometry netconvert builds."""

import dataclasses

import numpy as np
import pytest
import sumolib

from data_tools.sumo.config import NetworkConfig, SumoConfig
from data_tools.sumo.network import build_network, reference_line, sample_network
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError

TINY = default_config_path("tiny/sumo.yaml")


@pytest.mark.parametrize("lanes", ["[0,0]", "[2,7]", "[1,3]"])
def test_sumo_impossible_lane_count_is_a_config_error_naming_the_key(lanes):
    with pytest.raises(ConfigError, match=r"network\.lanes"):
        load_config(TINY, SumoConfig, [f"network.lanes={lanes}"])


@pytest.mark.parametrize("override, key", [("network.length=[-100,500]", "network.length"),
                                           ("network.length=[300,300]", "network.length"),
                                           ("traffic.density=[0,10]", "traffic.density"),
                                           ("traffic.car_following={Wiedemann: 1.0}", "traffic.car_following"),
                                           ("traffic.truck.width=[2.6,2.4]", "traffic.truck.width"),
                                           ("recording.lanechange_duration=0.0", "recording.lanechange_duration")])
def test_sumo_impossible_values_are_config_errors_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(TINY, SumoConfig, [override])


def _params(**kw):
    p = sample_network(NetworkConfig(), np.random.default_rng(0))
    base = dict(lanes=3, length=800.0, lane_width=3.5, curvature=0.0, on_ramp=False, off_ramp=False)
    return dataclasses.replace(p, **{**base, **kw})


def test_sumo_straight_network_lanes_are_stacked_right_of_the_reference_line(tmp_path):
    net = build_network(_params(), tmp_path)
    sumo_net = sumolib.net.readNet(str(net.net_file))
    assert net.main_edges == ("main0",)
    lanes = sumo_net.getEdge("main0").getLanes()
    assert len(lanes) == 3
    # lane i centre is (3 - i - 0.5) * 3.5 m right of the left border y = 0 (lane 0 rightmost)
    for i, lane in enumerate(lanes):
        shape = np.asarray(lane.getShape())
        assert lane.getWidth() == pytest.approx(3.5)
        np.testing.assert_allclose(shape[:, 1], -(3 - i - 0.5) * 3.5, atol=1e-6)
        assert shape[0, 0] == pytest.approx(0.0, abs=1e-6) and shape[-1, 0] == pytest.approx(800.0, abs=1e-6)


def test_sumo_ramps_add_an_acceleration_and_a_deceleration_lane(tmp_path):
    p = _params(lanes=2, length=1500.0, on_ramp=True, off_ramp=True)
    net = build_network(p, tmp_path)
    sumo_net = sumolib.net.readNet(str(net.net_file))
    lanes = [sumo_net.getEdge(e).getLaneNumber() for e in net.main_edges]
    assert lanes == [2, 3, 2, 3, 2]  # before merge, acceleration lane, middle, deceleration lane, after diverge
    assert net.routes["ramp"][0] == "on_ramp" and net.routes["exit"][-1] == "off_ramp"
    accel = sumo_net.getEdge(net.main_edges[1])
    assert accel.getLength() == pytest.approx(p.accel_length, abs=10.0)  # less the junctions
    # the on-ramp feeds the acceleration lane, which ends without a successor (vehicles must merge)
    assert [c.getToLane().getID() for c in sumo_net.getEdge("on_ramp").getLanes()[0].getOutgoing()] == [
        f"{net.main_edges[1]}_0"]
    assert accel.getLanes()[0].getOutgoing() == []
    assert [c.getToLane().getID() for c in sumo_net.getEdge(net.main_edges[3]).getLanes()[0].getOutgoing()] == [
        "off_ramp_0"]


def test_sumo_curved_reference_line_turns_by_the_integrated_curvature():
    k, period = 0.001, 1000.0
    p = _params(curvature=k, bend_length=period, length=1000.0)
    s = np.array([0.0, period / 2, period])
    pts, theta = reference_line(p, s)
    # theta(s) = k P / (2 pi) (1 - cos(2 pi s / P)): peak k P / pi at half a period, back to 0 after one
    np.testing.assert_allclose(theta, [0.0, k * period / np.pi, 0.0], atol=1e-9)
    dense = np.linspace(0.0, period, 2001)
    line, _ = reference_line(p, dense)
    arc = np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1))
    assert arc == pytest.approx(period, rel=1e-4)  # parametrised by arc length
    assert pts[1, 1] > 0.0  # positive curvature bends left (north) first
