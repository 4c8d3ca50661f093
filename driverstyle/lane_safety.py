"""MOBIL's safety criterion on the lane-change columns: the one rule every learned lane-change
decision passes, in every adapter (``drive``, ``simulate``, highway-env's crosscheck) and in the
lane-change head itself (``TrainConfig.lane_safety``), which learns and draws its decisions among
the sides the rule leaves open. Pure numpy on the table's conventions (:mod:`driverstyle.lanes`),
so that ``driverstyle.learn`` reads it without importing a simulator."""

from __future__ import annotations

import numpy as np

from driverstyle.types import lane_exists_column, neighbour_gap_column, neighbour_speed_column

#: The IDM that judges a learned lane change's safety (:func:`safe_lane_requests`), whose real
#: neighbours' models are unknown to the controller: the ``lane_changing`` scenario's background
#: drivers, whose braking the MOBIL experts' own safety criterion weighed.
REFERENCE_IDM = dict(accel=1.5, decel=2.5, tau=1.5, min_gap=2.5, delta=4.0)  # m/s², m/s², s, m, -
#: b_safe, m/s²: the braking a learned lane change may impose (MOBIL's and the experts' 2 m/s²).
MAX_BRAKING_IMPOSED = 2.0


def interaction_braking(speed, gap, leader_speed, *, accel=REFERENCE_IDM["accel"], decel=REFERENCE_IDM["decel"],
                        tau=REFERENCE_IDM["tau"], min_gap=REFERENCE_IDM["min_gap"]):
    """The braking (m/s², ≥ 0; NaN for a gap whose leader speed is NaN) an IDM's interaction term
    asks of a driver at ``speed`` (m/s) behind a leader at ``leader_speed`` (m/s) ``gap`` m ahead
    (NaN gap: none, 0): a·(s*/s)², MOBIL's "imposed" deceleration without the free-road term, which
    a lane change leaves as it was. The IDM is :data:`REFERENCE_IDM` unless ``accel``, ``decel``
    (m/s²), ``tau`` (s) and ``min_gap`` (m) say otherwise (a driver's own, for its own gain). numpy
    (float64) or torch; a missing neighbour gives no NaN gradient (the term is taken on stand-ins,
    then dropped)."""
    xp = array_module(speed)
    if xp is np:
        speed, gap, leader_speed = (np.asarray(a, dtype=np.float64) for a in (speed, gap, leader_speed))
    present = ~xp.isnan(gap)
    leader_speed = xp.where(present, leader_speed, speed)
    dynamic = speed * tau + speed * (speed - leader_speed) / (2.0 * (accel * decel) ** 0.5)
    s_star = min_gap + xp.maximum(dynamic, xp.zeros_like(dynamic))
    room = xp.where(present, gap, 1.0).clip(min=1e-3)
    with np.errstate(invalid="ignore", divide="ignore"):  # numpy's inf / inf: a NaN, as before
        return xp.where(present, accel * (s_star / room) ** 2, 0.0)


def array_module(value):
    """torch for a tensor, numpy otherwise (torch imported only when it already is)."""
    import sys

    torch = sys.modules.get("torch")
    return torch if torch is not None and isinstance(value, torch.Tensor) else np


def safe_sides(neighbours: dict[str, np.ndarray], speed: np.ndarray, *,
               max_braking_imposed: float = MAX_BRAKING_IMPOSED) -> dict[str, np.ndarray]:
    """Per side ("left", "right"), bool per vehicle: whether a change there passes MOBIL's safety
    criterion, the one the experts' decisions obeyed, on the lane-change columns ``neighbours``
    (:mod:`driverstyle.lanes`' conventions; NaN: no neighbour) and the vehicles' ``speed`` (m/s).
    A side passes where its lane exists, neither its leader nor its follower overlaps the vehicle
    (gaps > 0), and neither the new follower behind the vehicle nor the vehicle behind its new
    leader would have to brake harder than ``max_braking_imposed`` (m/s², by :data:`REFERENCE_IDM`)."""
    speed = np.nan_to_num(np.asarray(speed, dtype=float))
    out = {}
    for side in ("left", "right"):
        lead_gap, lag_gap = neighbours[neighbour_gap_column(side, "leader")], neighbours[neighbour_gap_column(side, "follower")]
        lead_speed = speed + neighbours[neighbour_speed_column(side, "leader")]
        lag_speed = speed + neighbours[neighbour_speed_column(side, "follower")]
        with np.errstate(invalid="ignore"):
            room = ~(lead_gap <= 0) & ~(lag_gap <= 0)  # NaN (no neighbour) is room
        out[side] = (room & np.asarray(neighbours[lane_exists_column(side)], dtype=bool)
                     & (interaction_braking(lag_speed, lag_gap, speed) <= max_braking_imposed)
                     & (interaction_braking(speed, lead_gap, lead_speed) <= max_braking_imposed))
    return out


def safe_lane_requests(directions: np.ndarray, neighbours: dict[str, np.ndarray], speed: np.ndarray, *,
                       max_braking_imposed: float = MAX_BRAKING_IMPOSED) -> np.ndarray:
    """``directions`` (+1 left, −1 right, 0 keep; one per vehicle) with the requests that
    :func:`safe_sides` refuses set to 0. Every adapter applies learned decisions through this one
    rule, and the simulator's own check (no immediate collision) on top; the lane-change head
    learns and draws its decisions among the sides the same rule leaves open
    (:func:`driverstyle.learn.networks.lane_mask`)."""
    directions = np.asarray(directions, dtype=np.int64)
    out = directions.copy()
    if not directions.any():
        return out
    safe = safe_sides(neighbours, speed, max_braking_imposed=max_braking_imposed)
    for side, sign in (("left", 1), ("right", -1)):
        out[(directions == sign) & ~safe[side]] = 0
    return out
