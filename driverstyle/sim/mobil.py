"""MOBIL lane-change decisions (Kesting, Treiber & Helbing, 2007) for IDM traffic, in numpy.

SUMO has no MOBIL; the SUMO adapter calls :func:`mobil_decisions` on the state it reads in one
batch each step and applies the outcome with ``changeLane``. The rules are those of highway-env's
``IDMVehicle.mobil``:

1. safety: the new follower must not have to brake harder than ``max_braking_imposed``, nor the
   changing vehicle itself behind its new leader;
2. incentive: my acceleration gain plus ``politeness`` times my old and new followers' gains must
   exceed ``min_acc_gain``; with a keep-right bias ``right_bias`` (asymmetric MOBIL) the
   incentive of a change to the right is that much larger, and of one to the left that much smaller.

Where both sides pass, the one with the larger incentive wins (highway-env takes the last side
it examines; a tie-break by gain is the same rule in every case that matters and is symmetric).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from driverstyle.idm import idm_accel
from driverstyle.scenario import MobilParams
from driverstyle.sim.base import LaneIndex, TrafficState


def _accel(state: TrafficState, who: np.ndarray, front: np.ndarray) -> np.ndarray:
    """IDM acceleration of vehicles ``who`` behind vehicles ``front`` (-1: none); 0 where who is -1."""
    w = np.maximum(who, 0)
    f = np.maximum(front, 0)
    gap = np.where(
        front >= 0, state.position[f] - state.length[f] - state.position[w], np.inf
    )
    acc = idm_accel(
        state.speed[w],
        gap,
        state.speed[f],
        accel=state.idm_accel[w],
        decel=state.idm_decel[w],
        tau=state.idm_tau[w],
        min_gap=state.idm_min_gap[w],
        desired_speed=state.idm_desired_speed[w],
        delta=state.idm_delta[w],
    )
    return np.where(who >= 0, acc, 0.0)


def mobil_decisions(
    state: TrafficState, candidates: np.ndarray, params: MobilParams, n_lanes: int
) -> tuple[np.ndarray, np.ndarray]:
    """Decide lane changes for the vehicles ``candidates`` (indices into ``state``).

    Returns ``(vehicles, target_lanes)``: the candidates that change, and to which lane.
    Changes decided in the same instant are accepted one at a time, the largest incentive first,
    each later one re-checked against the lanes as the earlier ones leave them; so two vehicles
    never merge into the same gap from both sides (highway-env aborts such a change instead).
    """
    pending = np.asarray(candidates, dtype=int)
    movers, targets = [], []
    while pending.size:
        who, lanes, gains = _mobil_round(state, pending, params, n_lanes)
        if who.size == 0:
            break
        best = int(np.argmax(gains))
        movers.append(int(who[best]))
        targets.append(int(lanes[best]))
        lane = state.lane.copy()
        lane[who[best]] = lanes[best]
        state = replace(state, lane=lane)
        pending = np.setdiff1d(who, who[best])  # only those that still wanted to change
    return np.array(movers, dtype=int), np.array(targets, dtype=int)


def _mobil_round(
    state: TrafficState, candidates: np.ndarray, params: MobilParams, n_lanes: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One vectorised MOBIL pass: who would change, to which lane, with which incentive."""
    pos = state.position[candidates]
    lane = state.lane[candidates]
    index = LaneIndex(state)
    old_lead, old_follow = index.neighbours(lane, pos, candidates)
    self_a = _accel(state, candidates, old_lead)
    old_follow_a = _accel(state, old_follow, candidates)
    old_follow_pred_a = _accel(state, old_follow, old_lead)

    best_gain = np.full(candidates.size, -np.inf)
    best_lane = np.full(candidates.size, -1)
    for direction in (-1, 1):
        new_lane = lane + direction
        valid = (new_lane >= 0) & (new_lane < n_lanes)
        if not valid.any():
            continue
        new_lane_q = np.where(valid, new_lane, lane)
        new_lead, new_follow = index.neighbours(new_lane_q, pos, candidates)
        new_follow_a = _accel(state, new_follow, new_lead)
        new_follow_pred_a = _accel(state, new_follow, candidates)
        self_pred_a = _accel(state, candidates, new_lead)
        # Physical room: no overlap with the new leader or the new follower.
        c, nl, nf = candidates, np.maximum(new_lead, 0), np.maximum(new_follow, 0)
        room = np.where(new_lead >= 0, state.position[nl] - state.length[nl] - state.position[c] > 0, True)
        room &= np.where(new_follow >= 0, state.position[c] - state.length[c] - state.position[nf] > 0, True)
        safe = (new_follow_pred_a >= -params.max_braking_imposed) & (self_pred_a >= -params.max_braking_imposed)
        gain = self_pred_a - self_a + params.politeness * (
            new_follow_pred_a - new_follow_a + old_follow_pred_a - old_follow_a
        )
        if params.right_bias:
            # Asymmetric MOBIL's keep-right directive: the bias helps a change to the right and
            # holds one to the left back (skipped at 0, so symmetric traffic is left untouched).
            gain = gain - direction * params.right_bias
        ok = valid & room & safe & (gain >= params.min_acc_gain) & (gain > best_gain)
        best_gain = np.where(ok, gain, best_gain)
        best_lane = np.where(ok, new_lane, best_lane)
    change = best_lane >= 0
    return candidates[change], best_lane[change], best_gain[change]
