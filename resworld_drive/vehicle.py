"""The simulated ego: a kinematic bicycle and the controller that tracks a plan, at 10 Hz.

Follows NAVSIM's PDM simulation (itself nuPlan's ``LQRTracker`` driving a
``KinematicBicycleModel``): a planned trajectory is never scored as raw waypoints; the
ego tracks it with an LQR controller for the plan's horizon and the states it reaches
are what the metrics see.

* Bicycle: rear-axle reference point (the ego frame's origin), ``x' = v cos(psi)``,
  ``y' = v sin(psi)``, ``psi' = v tan(delta) / L``, ``v' = a``, ``delta' = u``. Each
  step holds the (rate-limited) steering and the (limited) acceleration constant and
  integrates exactly: an arc of constant curvature whose length is that of constant
  acceleration, so constant steering at constant speed gives an exact circle of radius
  ``L / tan(delta)``. The speed never goes negative (the ego brakes to a stop, it does
  not reverse).
* Wheelbase from the footprint: the released box centre sits ``EGO_CENTRE_AHEAD_M``
  ahead of the rear axle; with the axles symmetric about the box centre the wheelbase
  is twice that, 2.8 m of the 4.084 m body (0.69 of the length; a Chrysler Pacifica,
  nuPlan's ego, has 3.09 m of 5.18 m).
* Tracker, lateral as nuPlan's ``LQRTracker`` (NAVSIM's defaults): finite-horizon LQR
  (10 steps of 0.1 s) on [lateral error, heading error, steering angle] with the
  steering rate as input (``Q = diag(1, 10, 0)``, ``R = 1``), linearised about the
  reference speeds over the horizon, around the reference curvature's steering
  feed-forward; the steering is held while the ego stands. Longitudinal: LQR on the
  double integrator [along-track position error, speed error] with the acceleration
  as input around the reference's own acceleration (``Q = diag(1, 1)``, ``R = 1``:
  gains ``sqrt(q_s / r) = 1 s^-2`` and ``sqrt(q_v / r + 2 sqrt(q_s / r)) = 1.73 s^-1``),
  and a proportional stop (0.5 s^-1) once the reference and the ego are both below
  0.2 m/s. nuPlan's longitudinal LQR tracks the speed alone; tracking the position too
  keeps the ego at the stop a plan asks for instead of creeping past it.
* The plan (six waypoints at 0.5 ... 3.0 s, planning frame at plan time) becomes a
  time-parametrised reference by cubic Hermite interpolation through the ego's position
  at plan time and the waypoints, with the ego's velocity as the first tangent and
  finite differences elsewhere, so that heading, speed and curvature are continuous.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from resworld.geometry import planning_xy_to_ego
from resworld_data.world import EGO_CENTRE_AHEAD_M, EGO_SIZE_M

from .scoring import EgoTrajectory
from .types import PLAN_INTERVAL_S, PLAN_STEPS, EgoState, check_plan

CONTROL_DT_S = 0.1  # 10 Hz, NAVSIM's simulation and the tracker's discretisation
MIN_LQR_SPEED_MPS = 1.0  # speed floor of the lateral linearisation
GRID_TAIL_S = 1.2  # the reference grid reaches this far past the plan's last waypoint (> one tracking horizon)


@dataclass(frozen=True)
class VehicleParams:
    """Footprint and physical limits of the simulated ego (SI units, radians)."""

    length_m: float = EGO_SIZE_M[0]
    width_m: float = EGO_SIZE_M[1]
    centre_ahead_m: float = EGO_CENTRE_AHEAD_M  # box centre ahead of the rear axle
    wheelbase_m: float = 2.0 * EGO_CENTRE_AHEAD_M
    max_steering_rad: float = np.pi / 3  # nuPlan's bicycle limit
    max_steering_rate_rps: float = 0.8  # a hand turning the wheel briskly (about 1 rad/s at the wheels)
    max_accel_mps2: float = 3.0
    max_decel_mps2: float = 8.0  # braking limit, as the world's IDM traffic

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "wheelbase_m", "max_steering_rad", "max_steering_rate_rps",
                     "max_accel_mps2", "max_decel_mps2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"VehicleParams.{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrackerParams:
    """LQR tracker weights (nuPlan ``LQRTracker`` / NAVSIM defaults)."""

    q_station: float = 1.0  # along-track position error, longitudinal LQR
    q_speed: float = 1.0  # speed error, longitudinal LQR
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering
    r_lateral: float = 1.0
    horizon_steps: int = 10  # 1 s at 10 Hz
    stopping_gain: float = 0.5  # proportional braking once both speeds are under stopping_speed
    stopping_speed_mps: float = 0.2

    def __post_init__(self) -> None:
        if self.horizon_steps < 1:
            raise ValueError(f"TrackerParams.horizon_steps must be >= 1, got {self.horizon_steps}")
        if self.r_longitudinal <= 0 or self.r_lateral <= 0 or self.q_station < 0 or self.q_speed < 0:
            raise ValueError("TrackerParams.r_longitudinal and r_lateral must be positive, q_station and q_speed >= 0")


def step(state: EgoState, accel: float, steering_rate: float, dt: float = CONTROL_DT_S,
         params: VehicleParams = VehicleParams()) -> EgoState:
    """Advance the bicycle by ``dt`` under an acceleration and steering-rate command (both clipped)."""
    rate = float(np.clip(steering_rate, -params.max_steering_rate_rps, params.max_steering_rate_rps))
    steering = float(np.clip(state.steering + rate * dt, -params.max_steering_rad, params.max_steering_rad))
    a = float(np.clip(accel, -params.max_decel_mps2, params.max_accel_mps2))
    v0 = state.speed
    v1 = v0 + a * dt
    if v1 < 0.0:  # stops within the step: the distance to standstill, then rest
        ds = v0 * v0 / (2.0 * -a) if a < 0 else 0.0
        v1 = 0.0
    else:
        ds = v0 * dt + 0.5 * a * dt * dt
    kappa = np.tan(steering) / params.wheelbase_m
    dpsi = ds * kappa
    # exact arc: chord of length 2 sin(dpsi/2)/kappa along the mean heading
    chord = ds * (np.sinc(dpsi / (2.0 * np.pi)))  # np.sinc(x) = sin(pi x)/(pi x)
    mid = state.heading + 0.5 * dpsi
    return EgoState(
        x=state.x + chord * np.cos(mid),
        y=state.y + chord * np.sin(mid),
        heading=float(state.heading + dpsi),
        speed=float(v1),
        steering=steering,
        accel=a,
        yaw_rate=float(dpsi / dt),
    )


@dataclass(frozen=True, eq=False)
class Reference:
    """A plan as a world-frame trajectory of time since plan time (cubic Hermite).

    ``times`` (K,) knot times from 0; ``points`` (K, 2) world positions of the ego origin;
    ``tangents`` (K, 2) velocities at the knots. Past the last knot the trajectory goes
    on straight at its final velocity.
    """

    times: np.ndarray
    points: np.ndarray
    tangents: np.ndarray
    start_heading: float
    grid: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # the controller reads the reference on its own 10 Hz grid, from plan time to past
        # the horizon by one tracking horizon: computed once per plan
        n = int(round((self.times[-1] + GRID_TAIL_S) / CONTROL_DT_S)) + 1
        object.__setattr__(self, "grid", self.profile(np.arange(n) * CONTROL_DT_S))

    def window(self, t: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``profile`` at t, t + dt, ..., t + (n - 1) dt for ``t`` on the control grid."""
        k = int(round(t / CONTROL_DT_S))
        if abs(k * CONTROL_DT_S - t) > 1e-6 or k + n > len(self.grid[0]):
            raise ValueError(f"reference read at t = {t:.3f} s, off its 0.1 s grid or past its end")
        return tuple(a[k:k + n] for a in self.grid)  # type: ignore[return-value]

    @staticmethod
    def from_plan(state: EgoState, plan: np.ndarray) -> "Reference":
        """The reference for waypoints (6, 2) in the planning frame of ``state``'s pose."""
        waypoints = check_plan(plan)
        ego = planning_xy_to_ego(waypoints)  # (6, 2) x forward, y left
        c, s = np.cos(state.heading), np.sin(state.heading)
        world = np.stack([state.x + c * ego[:, 0] - s * ego[:, 1], state.y + s * ego[:, 0] + c * ego[:, 1]], axis=1)
        points = np.concatenate([[[state.x, state.y]], world])  # (7, 2)
        times = np.arange(PLAN_STEPS + 1) * PLAN_INTERVAL_S
        tangents = np.empty_like(points)
        tangents[0] = state.speed * np.array([c, s])
        tangents[1:-1] = (points[2:] - points[:-2]) / (2.0 * PLAN_INTERVAL_S)
        tangents[-1] = (points[-1] - points[-2]) / PLAN_INTERVAL_S
        return Reference(times, points, tangents, float(state.heading))

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (T, 2), velocities (T, 2), accelerations (T, 2) at times ``t`` (T,)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        h = PLAN_INTERVAL_S
        last = self.times[-1]
        tc = np.clip(t, 0.0, last)
        i = np.minimum((tc / h).astype(np.int64), len(self.times) - 2)
        u = (tc - self.times[i]) / h
        p0, p1 = self.points[i], self.points[i + 1]
        m0, m1 = self.tangents[i] * h, self.tangents[i + 1] * h
        u2, u3 = u * u, u * u * u
        h00, h10, h01, h11 = 2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u, -2 * u3 + 3 * u2, u3 - u2
        pos = h00[:, None] * p0 + h10[:, None] * m0 + h01[:, None] * p1 + h11[:, None] * m1
        d00, d10, d01, d11 = 6 * u2 - 6 * u, 3 * u2 - 4 * u + 1, -6 * u2 + 6 * u, 3 * u2 - 2 * u
        vel = (d00[:, None] * p0 + d10[:, None] * m0 + d01[:, None] * p1 + d11[:, None] * m1) / h
        e00, e10, e01, e11 = 12 * u - 6, 6 * u - 4, -12 * u + 6, 6 * u - 2
        acc = (e00[:, None] * p0 + e10[:, None] * m0 + e01[:, None] * p1 + e11[:, None] * m1) / (h * h)
        beyond = t > last
        if np.any(beyond):
            pos[beyond] = self.points[-1] + (t[beyond] - last)[:, None] * self.tangents[-1]
            vel[beyond] = self.tangents[-1]
            acc[beyond] = 0.0
        return pos, vel, acc

    def profile(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Positions (T, 2), headings (T,), speeds (T,) and curvatures (T,) at times ``t``.

        ``t`` increasing from plan time. Where the reference is (nearly) at rest its
        heading is undefined: it keeps the last defined heading (the ego's at plan time
        before any) and a zero curvature.
        The ego never reverses, so a reference moving backwards (more than 90 degrees
        off that heading) counts as at rest too: a plan that stops short of where the
        ego already is asks for a stop, not a U-turn.
        """
        pos, vel, acc = self.sample(t)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        heading = np.arctan2(vel[:, 1], vel[:, 0])
        moving = speed > 0.1
        prev = self.start_heading
        for k in range(len(heading)):  # forward fill, then unwrap against the previous
            turn = float(np.angle(np.exp(1j * (heading[k] - prev))))
            if moving[k] and abs(turn) < np.pi / 2:
                heading[k] = prev + turn
            else:
                moving[k] = False
                heading[k] = prev
            prev = heading[k]
        speed = np.where(moving, speed, 0.0)
        cross = vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]
        curvature = np.where(moving, cross / np.maximum(speed, 0.1) ** 3, 0.0)
        return pos, heading, speed, curvature


def _lateral_gain(speeds: np.ndarray, params: VehicleParams, tracker: TrackerParams, dt: float) -> np.ndarray:
    """First-step gain (3,) of the finite-horizon LQR on [lateral error, heading error, steering].

    Linearised bicycle about the reference (small errors, steering measured from the
    feed-forward angle): ``e_lat += v_k dt e_head``, ``e_head += v_k dt / L * delta``,
    ``delta += dt u``, with ``v_k`` the reference speed at each step of the horizon
    (nuPlan linearises about its velocity profile the same way). Backward Riccati
    recursion over ``horizon_steps``; with the single input ``B = [0, 0, dt]`` the gain
    is ``dt P[2] A / (r + dt^2 P[2, 2])``.
    """
    # scalar recursion on the six entries of the symmetric P: this runs at every control
    # step of every simulated plan, and 3x3 numpy calls cost more than the arithmetic
    q0, q1, q2 = tracker.q_lateral
    r = tracker.r_lateral
    p00, p01, p02, p11, p12, p22 = q0, 0.0, 0.0, q1, 0.0, q2
    g = (0.0, 0.0, 0.0)
    for v in speeds[::-1].tolist():
        a, b = v * dt, v * dt / params.wheelbase_m
        m0 = (p00, a * p00 + p01, b * p01 + p02)  # rows of P A
        m1 = (p01, a * p01 + p11, b * p11 + p12)
        m2 = (p02, a * p02 + p12, b * p12 + p22)
        k = dt / (r + dt * dt * p22)
        g = (k * m2[0], k * m2[1], k * m2[2])
        r1 = (a * m0[0] + m1[0], a * m0[1] + m1[1], a * m0[2] + m1[2])  # rows of A' P A
        r2 = (b * m1[0] + m2[0], b * m1[1] + m2[1], b * m1[2] + m2[2])
        # P = Q + A'PA - A'PB K, and A'PB = dt (PA)[2] for a symmetric P
        p00 = q0 + m0[0] - dt * m2[0] * g[0]
        p01 = m0[1] - dt * m2[0] * g[1]
        p02 = m0[2] - dt * m2[0] * g[2]
        p11 = q1 + r1[1] - dt * m2[1] * g[1]
        p12 = r1[2] - dt * m2[1] * g[2]
        p22 = q2 + r2[2] - dt * m2[2] * g[2]
    return np.array(g)


def control(state: EgoState, reference: Reference, t: float, params: VehicleParams = VehicleParams(),
            tracker: TrackerParams = TrackerParams(), dt: float = CONTROL_DT_S) -> tuple[float, float]:
    """(acceleration, steering rate) that tracks ``reference`` from ``state`` at plan-relative time ``t``."""
    n = tracker.horizon_steps
    pos, heading, speed, curvature = reference.window(t, n + 1)

    dx, dy = state.x - pos[0, 0], state.y - pos[0, 1]
    c, s = np.cos(heading[0]), np.sin(heading[0])

    # longitudinal: infinite-horizon LQR of the double integrator, closed-form gains
    stopping = float(speed[0]) < tracker.stopping_speed_mps and state.speed < tracker.stopping_speed_mps
    if stopping:
        return float(-tracker.stopping_gain * state.speed), 0.0  # standing: the steering would only wind up
    k_station = np.sqrt(tracker.q_station / tracker.r_longitudinal)
    k_speed = np.sqrt(tracker.q_speed / tracker.r_longitudinal + 2.0 * k_station)
    station_error = -(c * dx + s * dy)  # positive = the reference is ahead of the ego
    accel = float((speed[1] - speed[0]) / dt + k_station * station_error + k_speed * (speed[0] - state.speed))

    # lateral: errors in the frame of the reference pose at t
    feed_forward = np.arctan(params.wheelbase_m * curvature[:2])  # steering the reference needs, now and next
    lateral_error = -s * dx + c * dy  # positive = ego left of the reference
    heading_error = float(np.angle(np.exp(1j * (state.heading - heading[0]))))
    x = np.array([lateral_error, heading_error, state.steering - feed_forward[0]])
    # speeds along the horizon: the ego's now, the reference's after; never below a walking
    # pace, where the linearisation's tiny lateral authority would ask for huge steering
    speeds = np.maximum(np.concatenate([[state.speed], speed[1:n]]), MIN_LQR_SPEED_MPS)
    gain = _lateral_gain(speeds, params, tracker, dt)
    steering_rate = float(-(gain @ x) + (feed_forward[1] - feed_forward[0]) / dt)
    return float(accel), steering_rate


def simulate_plan(state: EgoState, plan: np.ndarray, duration_s: float = PLAN_STEPS * PLAN_INTERVAL_S,
                  params: VehicleParams = VehicleParams(), tracker: TrackerParams = TrackerParams(),
                  dt: float = CONTROL_DT_S) -> list[EgoState]:
    """Track ``plan`` (planning frame of ``state``) from ``state`` for ``duration_s``: the PDM simulation.

    Returns the states at 0, dt, ..., duration_s (``round(duration_s / dt) + 1`` states,
    the first being ``state``).
    """
    reference = Reference.from_plan(state, plan)
    states = [state]
    for k in range(int(round(duration_s / dt))):
        accel, rate = control(states[-1], reference, k * dt, params, tracker, dt)
        states.append(step(states[-1], accel, rate, dt, params))
    return states


def box_centre(state: EgoState, params: VehicleParams = VehicleParams()) -> np.ndarray:
    """World xy (2,) of the footprint's centre (``centre_ahead_m`` ahead of the rear axle)."""
    return np.array([state.x + params.centre_ahead_m * np.cos(state.heading),
                     state.y + params.centre_ahead_m * np.sin(state.heading)])


def states_arrays(states: list[EgoState], params: VehicleParams = VehicleParams()) -> dict[str, np.ndarray]:
    """Column arrays of a state sequence: ``xy`` (T, 2) rear axle, ``centre`` (T, 2) box centre,
    ``heading``, ``speed``, ``steering``, ``accel``, ``yaw_rate`` (T,)."""
    heading = np.array([s.heading for s in states])
    xy = np.array([[s.x, s.y] for s in states])
    centre = xy + params.centre_ahead_m * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    return {
        "xy": xy,
        "centre": centre,
        "heading": heading,
        "speed": np.array([s.speed for s in states]),
        "steering": np.array([s.steering for s in states]),
        "accel": np.array([s.accel for s in states]),
        "yaw_rate": np.array([s.yaw_rate for s in states]),
    }


def ego_trajectory(states: list[EgoState], params: VehicleParams = VehicleParams(),
                   times: np.ndarray | None = None) -> EgoTrajectory:
    """The scores' view of simulated states: box centres, headings, speeds (10 Hz from 0 by default)."""
    cols = states_arrays(states, params)
    time_s = np.arange(len(states)) * CONTROL_DT_S if times is None else np.asarray(times, dtype=np.float64)
    return EgoTrajectory(time_s=time_s, xy=cols["centre"], heading=cols["heading"], speed=cols["speed"],
                         length=params.length_m, width=params.width_m, rear_axle_offset_m=params.centre_ahead_m)
