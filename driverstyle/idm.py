"""The Intelligent Driver Model (Treiber, Hennecke & Helbing, 2000), vectorised in numpy.

The form is SUMO's (``MSCFModel_IDM``): the dynamic part of the desired gap is clipped at zero,
s* = s0 + max(0, v·T + v·Δv / (2·√(a·b))), so that a faster leader never pulls the follower
forward. :func:`idm_accel` is the plain IDM acceleration (MOBIL's and the insertion check's);
:func:`sumo_idm_next_speed` is the speed SUMO's IDM vehicle actually drives one step later, with
SUMO's sub-steps (``stepping``), its braking floor and its speed bounds.
"""

from __future__ import annotations

import math

import numpy as np

from driverstyle.types import SimulationError

NUMERICAL_EPS = 1e-3  # m and m/s; SUMO's guard against division by zero (NUMERICAL_EPS)


def idm_accel(
    speed: np.ndarray,
    gap: np.ndarray,
    leader_speed: np.ndarray,
    *,
    accel: np.ndarray,
    decel: np.ndarray,
    tau: np.ndarray,
    min_gap: np.ndarray,
    desired_speed: np.ndarray,
    delta: np.ndarray,
) -> np.ndarray:
    """IDM acceleration (m/s²). ``gap`` is bumper to bumper (m); NaN or inf means no leader.

    All arguments broadcast against each other, so one call serves a whole population.
    """
    speed = np.asarray(speed, dtype=float)
    gap = np.asarray(gap, dtype=float)
    free = accel * (1.0 - np.power(speed / np.maximum(NUMERICAL_EPS, desired_speed), delta))
    has_leader = np.isfinite(gap)
    s_star = idm_desired_gap(speed, np.where(has_leader, leader_speed, speed), accel=accel, decel=decel, tau=tau, min_gap=min_gap)
    safe_gap = np.maximum(NUMERICAL_EPS, np.where(has_leader, gap, 1.0))
    interaction = np.where(has_leader, (s_star / safe_gap) ** 2, 0.0)
    return free - accel * interaction


def idm_desired_gap(speed, leader_speed, *, accel, decel, tau, min_gap) -> np.ndarray:
    """IDM's desired gap s* (m, bumper to bumper) of a vehicle at ``speed`` behind one at
    ``leader_speed`` (m/s), in SUMO's form: s0 + max(0, v·T + v·Δv / (2·√(a·b))). It is also
    SUMO's safe gap for a lane change next to an IDM vehicle (``MSCFModel_IDM::getSecureGap``
    plus the minGap LC2013 keeps). Arguments broadcast."""
    speed = np.asarray(speed, dtype=float)
    dv = speed - np.asarray(leader_speed, dtype=float)
    return min_gap + np.maximum(0.0, speed * tau + speed * dv / (2.0 * np.sqrt(accel * decel)))


def idm_step(speed: np.ndarray, acc: np.ndarray, dt: float) -> np.ndarray:
    """Next speed (m/s) after applying ``acc`` for ``dt`` s; speeds never go negative."""
    return np.maximum(0.0, speed + acc * dt)


EMERGENCY_DECEL = 9.0  # m/s², SUMO's default emergencyDecel for passenger cars (our vTypes set it)
STEPPING = 0.25  # s, SUMO's default IDM ``stepping``: the IDM is integrated in steps of about this length
COMFORT_DECEL_FLOOR = 1.5  # m/s²; SUMO's IDM brakes at least this hard (if emergencyDecel allows) before it calls it an emergency
FREE_ROAD_GAP = 1e6  # m, the gap SUMO's IDM assumes on a free road
SNAP_TO_STOP = 1e-4  # m/s per s of step: SUMO sets a speed below this × dt to 0 (NUMERICAL_EPS_SPEED)
TIME_RESOLUTION = 1e-3  # s; SUMO's clock counts milliseconds, so a step is a whole number of them


def idm_iterations(dt: float, stepping: float = STEPPING) -> int:
    """How many IDM sub-steps SUMO takes per step of ``dt`` s (``myIterations``): the nearest
    whole number of ``stepping`` s sub-steps, at least one (one at 0.1 s, two at 0.5 s)."""
    return max(1, int(dt / stepping + 0.5))


def check_step_length(dt: float, *, stepping: float = STEPPING) -> float:
    """``dt`` as a float if SUMO can run a step of that length, else :class:`SimulationError`."""
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or not math.isfinite(dt) or dt <= 0:
        raise SimulationError(f"step length dt={dt!r} s is not valid; SUMO needs dt > 0, a whole number of {TIME_RESOLUTION:g} s")
    if abs(dt / TIME_RESOLUTION - round(dt / TIME_RESOLUTION)) > 1e-6:
        raise SimulationError(f"step length dt={dt!r} s is not a whole number of {TIME_RESOLUTION:g} s (SUMO's clock); valid: dt > 0 in steps of {TIME_RESOLUTION:g} s")
    if isinstance(stepping, bool) or not isinstance(stepping, (int, float, np.floating)) or not math.isfinite(stepping) or stepping <= 0:
        raise SimulationError(f"IDM stepping={stepping!r} s must be > 0")
    return float(dt)


def _idm_v(gap, speed, pred_speed, *, accel, tau, two_sqrt_ab, min_gap, desired_speed, delta, dt, iterations):
    """SUMO's ``MSCFModel_IDM::_v``: the IDM integrated over one step in ``iterations`` sub-steps,
    the leader at constant speed and the gap shrinking by the speed difference after each.
    ``min_gap`` is added to the desired gap (0 where SUMO's call leaves it out)."""
    v, g = speed, gap
    for _ in range(iterations):
        s = np.maximum(0.0, v * tau + v * (v - pred_speed) / two_sqrt_ab) + min_gap
        g = np.maximum(NUMERICAL_EPS, g)
        acc = accel * (1.0 - np.power(v / np.maximum(NUMERICAL_EPS, desired_speed), delta) - (s * s) / (g * g))
        v = np.maximum(0.0, v + acc * dt / iterations)
        g = g - np.maximum(0.0, (v - pred_speed) * dt / iterations)
    return v


def sumo_idm_next_speed(
    speed: np.ndarray,
    gap: np.ndarray,
    leader_speed: np.ndarray,
    *,
    accel: np.ndarray,
    decel: np.ndarray,
    tau: np.ndarray,
    min_gap: np.ndarray,
    desired_speed: np.ndarray,
    delta: np.ndarray,
    dt: float,
    emergency_decel: float = EMERGENCY_DECEL,
    stepping: float = STEPPING,
    road_left: np.ndarray | float = np.inf,
) -> np.ndarray:
    """Next speed (m/s) of a vehicle that SUMO drives with ``carFollowModel="IDM"`` (Euler update,
    action step = step), one step of ``dt`` s, with nothing but its leader (``gap`` bumper to
    bumper, m, NaN or inf for none) and its desired speed ``desired_speed`` (SUMO's speed the
    vehicle wants on the lane: speedFactor × limit, at most the vType's maxSpeed) to obey.

    SUMO's steps, in order (MSVehicle::planMove, MSCFModel::finalizeSpeed, MSCFModel_IDM):

    * the IDM is integrated over the step in :func:`idm_iterations` sub-steps (``stepping``);
    * the speed it plans is at most v + a·dt and the larger of v0 and the comfortable next
      speed v − B·dt, with B = max(b, min(emergency decel, 1.5 m/s²)) (IDM's minNextSpeed);
    * the free road: below that bound, IDM with a leader 1 km ahead at that speed; above it,
      IDM braking for a standing obstacle at the route's end, ``road_left`` m ahead (inf: an
      endless road, where the obstacle no longer counts);
    * the leader: IDM at the gap (its desired gap includes s0);
    * the speed is then kept between v − B·dt (or, if the plan brakes harder, down to
      v − emergency_decel·dt) and min(v0, v + a·dt, the plan); a speed below
      ``SNAP_TO_STOP``·dt becomes 0.

    Checked against SUMO's own runs over calibrate's whole parameter range in
    ``tests/test_idm_parity.py`` (to 1e-4 m/s per step). Raises :class:`SimulationError` for a
    step SUMO cannot take (see :func:`check_step_length`).
    """
    dt = check_step_length(dt, stepping=stepping)
    n = idm_iterations(dt, stepping)
    speed = np.asarray(speed, dtype=float)
    gap = np.asarray(gap, dtype=float)
    common = dict(accel=accel, tau=tau, two_sqrt_ab=2.0 * np.sqrt(accel * decel), desired_speed=desired_speed,
                  delta=delta, dt=dt, iterations=n)
    hard = np.maximum(decel, min(emergency_decel, COMFORT_DECEL_FLOOR))  # IDM's minNextSpeed
    comfortable = np.maximum(0.0, speed - hard * dt)
    emergency = np.maximum(0.0, speed - emergency_decel * dt)
    # planMove: SUMO's lane speed is never below the comfortable next speed.
    lane_max = np.maximum(desired_speed, comfortable)
    plan = np.minimum(speed + accel * dt, lane_max)
    # The free road (MSCFModel_IDM::freeSpeed at the route's end, arrivalSpeed = lane_max).
    secure = np.maximum(0.0, lane_max * tau + lane_max * lane_max / common["two_sqrt_ab"])
    seen = np.asarray(road_left, dtype=float) - lane_max * dt
    free = np.where(
        speed <= lane_max,
        _idm_v(FREE_ROAD_GAP, speed, lane_max, min_gap=0.0, **common),
        _idm_v(np.maximum(seen, secure), speed, 0.0, min_gap=0.0, **common),
    )
    free = np.maximum(NUMERICAL_EPS, np.where(seen < secure, np.minimum(free, lane_max), free))
    plan = np.minimum(plan, free)
    has_leader = np.isfinite(gap)
    follow = _idm_v(np.where(has_leader, gap, FREE_ROAD_GAP), speed, np.where(has_leader, leader_speed, 0.0),
                    min_gap=min_gap, **common)
    plan = np.where(has_leader, np.minimum(plan, follow), plan)
    # finalizeSpeed: brake at most comfortably unless the plan needs more, never beyond emergency.
    v_min = np.minimum(comfortable, np.maximum(plan, emergency))
    v_max = np.maximum(v_min, np.minimum(np.minimum(desired_speed, speed + accel * dt), plan))
    return np.where(v_max < SNAP_TO_STOP * dt, 0.0, v_max)
