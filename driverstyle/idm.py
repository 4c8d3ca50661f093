"""The Intelligent Driver Model (Treiber, Hennecke & Helbing, 2000), vectorised in numpy.

The form is SUMO's (``MSCFModel_IDM``): the dynamic part of the desired gap is clipped at zero,
s* = s0 + max(0, v·T + v·Δv / (2·√(a·b))), so that a faster leader never pulls the follower
forward. With SUMO's default ``stepping`` (0.25 s) and a 0.1 s step, SUMO integrates IDM once
per step, which is what :func:`idm_step` does.
"""

from __future__ import annotations

import numpy as np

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
    dv = speed - np.where(has_leader, leader_speed, speed)
    s_star = min_gap + np.maximum(0.0, speed * tau + speed * dv / (2.0 * np.sqrt(accel * decel)))
    safe_gap = np.maximum(NUMERICAL_EPS, np.where(has_leader, gap, 1.0))
    interaction = np.where(has_leader, (s_star / safe_gap) ** 2, 0.0)
    return free - accel * interaction


def idm_step(speed: np.ndarray, acc: np.ndarray, dt: float) -> np.ndarray:
    """Next speed (m/s) after applying ``acc`` for ``dt`` s; speeds never go negative."""
    return np.maximum(0.0, speed + acc * dt)


EMERGENCY_DECEL = 9.0  # m/s², SUMO's default emergencyDecel for passenger cars (our vTypes set it)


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
) -> np.ndarray:
    """Next speed (m/s) of a vehicle that SUMO drives with ``carFollowModel="IDM"``, one step of
    ``dt`` s (SUMO's default ``stepping`` gives one IDM iteration per 0.1 s step).

    SUMO does not apply the IDM acceleration raw: the IDM speed is capped by the maximum
    acceleration and by the desired speed v0 (SUMO's "vehicle max speed" on the lane), and a
    vehicle above v0 merely brakes comfortably (b) towards it unless IDM itself brakes harder,
    which SUMO allows down to the emergency deceleration. Checked against SUMO's own runs in
    ``tests/test_calibrate.py`` (to 1e-4 m/s per step).
    """
    acc = idm_accel(speed, gap, leader_speed, accel=accel, decel=decel, tau=tau, min_gap=min_gap,
                    desired_speed=desired_speed, delta=delta)
    candidate = np.minimum(speed + acc * dt, speed + accel * dt)
    comfortable = np.maximum(0.0, speed - decel * dt)
    capped = np.maximum(comfortable, np.minimum(desired_speed, candidate))
    hard = np.maximum(candidate, speed - emergency_decel * dt)
    return np.maximum(0.0, np.where(candidate >= comfortable, capped, hard))
