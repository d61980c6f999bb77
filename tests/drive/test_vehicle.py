"""The simulated ego: the kinematic bicycle against closed-form motion, the LQR tracker
against plans whose path is known, and the plan reference's edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from resworld.geometry import ego_xy_to_planning
from resworld_drive.types import EgoState, check_plan
from resworld_drive.vehicle import (
    CONTROL_DT_S,
    Reference,
    TrackerParams,
    VehicleParams,
    box_centre,
    simulate_plan,
    states_arrays,
    step,
)

PARAMS = VehicleParams()
TIMES = np.arange(1, 7) * 0.5


def _drive(state: EgoState, accel: float, rate: float, steps: int) -> list[EgoState]:
    out = [state]
    for _ in range(steps):
        out.append(step(out[-1], accel, rate, CONTROL_DT_S, PARAMS))
    return out


def _plan_from_ego(points_ego: np.ndarray) -> np.ndarray:
    """Waypoints given in the ego frame (x forward, y left) as a plan (planning frame)."""
    return ego_xy_to_planning(points_ego)


def test_wheelbase_follows_the_footprint() -> None:
    # the box centre sits midway between the axles
    assert PARAMS.wheelbase_m == pytest.approx(2 * PARAMS.centre_ahead_m)
    assert PARAMS.wheelbase_m == pytest.approx(2.8)
    centre = box_centre(EgoState(1.0, 2.0, np.pi / 2, 0.0))
    np.testing.assert_allclose(centre, [1.0, 3.4], atol=1e-12)


def test_straight_line_at_constant_speed_and_under_acceleration() -> None:
    heading = 0.7
    states = _drive(EgoState(3.0, -1.0, heading, 10.0), 0.0, 0.0, 20)  # 2 s at 10 m/s
    end = states[-1]
    np.testing.assert_allclose([end.x, end.y], [3.0 + 20.0 * np.cos(heading), -1.0 + 20.0 * np.sin(heading)],
                               atol=1e-9)
    assert end.heading == pytest.approx(heading) and end.speed == pytest.approx(10.0)

    states = _drive(EgoState(0.0, 0.0, 0.0, 2.0), 1.5, 0.0, 30)  # 3 s at 1.5 m/s^2
    assert states[-1].x == pytest.approx(2.0 * 3.0 + 0.5 * 1.5 * 9.0, abs=1e-9)  # 12.75 m
    assert states[-1].speed == pytest.approx(6.5)


def test_constant_steering_drives_an_exact_circle() -> None:
    delta = 0.2
    radius = PARAMS.wheelbase_m / np.tan(delta)  # 2.8 / tan(0.2) = 13.8128 m
    v = 5.0
    start = EgoState(0.0, 0.0, 0.0, v, steering=delta)
    states = _drive(start, 0.0, 0.0, 40)  # 4 s
    t = np.arange(41) * CONTROL_DT_S
    theta = v * t / radius
    cols = states_arrays(states)
    np.testing.assert_allclose(cols["xy"][:, 0], radius * np.sin(theta), atol=1e-9)
    np.testing.assert_allclose(cols["xy"][:, 1], radius * (1 - np.cos(theta)), atol=1e-9)
    np.testing.assert_allclose(cols["heading"], theta, atol=1e-12)
    np.testing.assert_allclose(cols["yaw_rate"][1:], v / radius, atol=1e-12)
    assert radius == pytest.approx(13.8128, abs=1e-4)
    # after 4 s: 20 m of arc, 1.4479 rad; worked end point (13.7087, 12.1200)
    np.testing.assert_allclose([states[-1].x, states[-1].y], [13.7087, 12.1200], atol=1e-4)


def test_braking_stops_without_reversing() -> None:
    states = _drive(EgoState(0.0, 0.0, 0.0, 4.0), -2.0, 0.0, 40)
    assert states[-1].speed == 0.0
    assert states[-1].x == pytest.approx(4.0 ** 2 / (2 * 2.0), abs=1e-9)  # 4 m to rest, then standing
    assert all(s.speed >= 0 for s in states)


def test_limits_clip_steering_rate_steering_and_acceleration() -> None:
    s = step(EgoState(0.0, 0.0, 0.0, 5.0), 100.0, 100.0, CONTROL_DT_S, PARAMS)
    assert s.steering == pytest.approx(PARAMS.max_steering_rate_rps * CONTROL_DT_S)
    assert s.accel == PARAMS.max_accel_mps2
    s = step(EgoState(0.0, 0.0, 0.0, 5.0, steering=PARAMS.max_steering_rad), -100.0, 100.0, CONTROL_DT_S, PARAMS)
    assert s.steering == pytest.approx(PARAMS.max_steering_rad)
    assert s.accel == -PARAMS.max_decel_mps2
    with pytest.raises(ValueError, match="wheelbase_m"):
        VehicleParams(wheelbase_m=0.0)
    with pytest.raises(ValueError, match="horizon_steps"):
        TrackerParams(horizon_steps=0)


def test_simulate_plan_returns_the_10hz_states_from_the_start() -> None:
    start = EgoState(1.0, 2.0, 0.3, 6.0)
    plan = _plan_from_ego(np.stack([6.0 * TIMES, np.zeros(6)], axis=1))
    states = simulate_plan(start, plan)
    assert len(states) == 31 and states[0] is start


def test_tracks_a_straight_plan() -> None:
    heading = -2.0
    start = EgoState(10.0, 5.0, heading, 8.0)
    plan = _plan_from_ego(np.stack([8.0 * TIMES, np.zeros(6)], axis=1))
    end = simulate_plan(start, plan)[-1]
    np.testing.assert_allclose([end.x, end.y], [10.0 + 24.0 * np.cos(heading), 5.0 + 24.0 * np.sin(heading)],
                               atol=1e-6)


def test_tracks_a_curved_plan_within_15_cm() -> None:
    """A 20 m radius left turn at 8 m/s, from straight wheels: the tracker has to turn them in."""
    radius, v = 20.0, 8.0
    theta = v * TIMES / radius
    plan = _plan_from_ego(np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], axis=1))
    cols = states_arrays(simulate_plan(EgoState(0.0, 0.0, 0.0, v), plan))
    t = np.arange(31) * CONTROL_DT_S
    expected = np.stack([radius * np.sin(v * t / radius), radius * (1 - np.cos(v * t / radius))], axis=1)
    error = np.linalg.norm(cols["xy"] - expected, axis=1)
    assert error.max() < 0.15, f"max tracking error {error.max():.3f} m"
    # interior waypoints' tangents are central differences, parallel to a circle's tangent there
    assert cols["heading"][25] == pytest.approx(v * 2.5 / radius, abs=0.03)


def test_tracks_a_braking_plan_and_a_lateral_offset() -> None:
    # 2 m/s^2 from 8 m/s: positions at the waypoint times within 5 cm
    along = 8.0 * TIMES - TIMES ** 2
    cols = states_arrays(simulate_plan(EgoState(0.0, 0.0, 0.0, 8.0), _plan_from_ego(np.stack([along, 0 * along], 1))))
    np.testing.assert_allclose(cols["xy"][5::5, 0], along, atol=0.05)
    # the last waypoint's tangent is the last half second's mean velocity: 2.5 m/s
    assert cols["speed"][-1] == pytest.approx(2.5, abs=0.05)
    # a plan 1 m to the left, already on it at 3 s: the ego closes most of the gap and drifts back never
    plan = _plan_from_ego(np.stack([8.0 * TIMES, np.ones(6)], axis=1))
    cols = states_arrays(simulate_plan(EgoState(0.0, 0.0, 0.0, 8.0), plan))
    assert 0.5 < cols["xy"][-1, 1] < 1.2
    assert np.all(np.diff(cols["xy"][:, 1]) > -1e-9)


def test_a_plan_behind_the_ego_asks_for_a_stop_not_a_u_turn() -> None:
    states = simulate_plan(EgoState(0.0, 0.0, 0.0, 8.0), np.zeros((6, 2)))
    cols = states_arrays(states)
    assert cols["speed"][-1] < 0.5
    assert np.abs(cols["xy"][:, 1]).max() < 1e-9 and np.abs(cols["heading"]).max() < 1e-9
    assert np.all(np.diff(cols["xy"][:, 0]) >= 0)


def test_reference_interpolates_through_the_waypoints() -> None:
    start = EgoState(0.0, 0.0, np.pi / 2, 4.0)  # facing +y: planning frame x right = world +x
    plan = np.array([[0.1, 2.0], [0.4, 4.0], [0.9, 6.0], [1.6, 8.0], [2.5, 10.0], [3.6, 12.0]])
    ref = Reference.from_plan(start, plan)
    pos, _, _ = ref.sample(TIMES)
    np.testing.assert_allclose(pos, plan, atol=1e-9)  # heading pi/2: world xy = planning xy here
    _, heading, speed, _ = ref.profile(np.array([0.0]))
    assert heading[0] == pytest.approx(np.pi / 2) and speed[0] == pytest.approx(4.0)


def test_check_plan_names_what_is_wrong() -> None:
    with pytest.raises(ValueError, match=r"shape \(6, 2\)"):
        check_plan(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        check_plan(np.full((6, 2), np.nan))
