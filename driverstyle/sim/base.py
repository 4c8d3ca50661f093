"""The interface every simulator adapter implements, and the episode loop that records rows.

The policy never sees a simulator: an adapter reports :class:`FollowerState` for the vehicles it
tracks (the trajectory table's columns) and takes accelerations back. :func:`run_episode` turns
that exchange into rows of the trajectory table, the same for every simulator.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd

from driverstyle.scenario import EpisodeSpec
from driverstyle.types import GAP_RANGE, LANE_CHANGE_COLUMN, SimulationError

#: s a requested lane change is held: SUMO (``changeLane``, ``changeLaneRelative``) and the
#: highway-env adapters execute it at the first step within this time where it is safe.
LANE_CHANGE_HOLD = 1.0
_LANE_KEY = 1e7  # m; longer than any road, so (lane, position) sorts as one number


@dataclass(frozen=True)
class TrafficState:
    """All vehicles on one edge at one instant, one array entry per vehicle (SI units).

    ``position`` is the front bumper along the edge. The ``idm_*`` arrays are each vehicle's own
    IDM parameters, which MOBIL uses to predict the accelerations of everybody involved.
    """

    lane: np.ndarray  # int, 0 = rightmost
    position: np.ndarray  # m
    speed: np.ndarray  # m/s
    length: np.ndarray  # m
    idm_accel: np.ndarray  # m/s²
    idm_decel: np.ndarray  # m/s²
    idm_tau: np.ndarray  # s
    idm_min_gap: np.ndarray  # m
    idm_desired_speed: np.ndarray  # m/s
    idm_delta: np.ndarray


class LaneIndex:
    """All vehicles sorted once by (lane, position), to answer many neighbour queries."""

    def __init__(self, state: TrafficState) -> None:
        self.state = state
        self.n = len(state.lane)
        key = state.lane * _LANE_KEY + state.position
        self.order = np.argsort(key, kind="stable")
        self.sorted_key = key[self.order]
        self.sorted_lane = state.lane[self.order]

    def _pick(self, k: np.ndarray, step: int, lane: np.ndarray, exclude: np.ndarray) -> np.ndarray:
        n, order = self.n, self.order
        k = np.where(order[np.minimum(np.maximum(k, 0), n - 1)] == exclude, k + step, k)
        kk = np.minimum(np.maximum(k, 0), n - 1)
        found = (k >= 0) & (k < n) & (self.sorted_lane[kk] == lane)
        return np.where(found, order[kk], -1)

    def neighbours(self, lane: np.ndarray, pos: np.ndarray, exclude: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Leader and follower indices (-1 when none) in ``lane`` of a vehicle at front bumper
        ``pos``: the first vehicle at or ahead of ``pos`` and the last at or behind it.
        ``exclude`` (the querying vehicle itself) is never its own neighbour."""
        if self.n == 0:
            return np.full(len(pos), -1), np.full(len(pos), -1)
        query = lane * _LANE_KEY + pos
        leader = self._pick(np.searchsorted(self.sorted_key, query, side="left"), 1, lane, exclude)
        follower = self._pick(np.searchsorted(self.sorted_key, query, side="right") - 1, -1, lane, exclude)
        return leader, follower


def neighbours(state: TrafficState, lane: np.ndarray, pos: np.ndarray, exclude: np.ndarray):
    """:meth:`LaneIndex.neighbours` for a single query batch."""
    return LaneIndex(state).neighbours(lane, pos, exclude)

def gaps_to_leaders(state: TrafficState, who: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bumper-to-bumper gap (m) and leader speed (m/s) of vehicles ``who`` in their own lane;
    NaN for both when there is no leader within :data:`GAP_RANGE`."""
    who = np.asarray(who, dtype=int)
    lead, _ = neighbours(state, state.lane[who], state.position[who], who)
    f = np.maximum(lead, 0)
    gap = np.where(lead >= 0, state.position[f] - state.length[f] - state.position[who], np.nan)
    far = ~(gap <= GAP_RANGE)
    return np.where(far, np.nan, gap), np.where(far, np.nan, state.speed[f])


@dataclass(frozen=True)
class FollowerState:
    """What a simulator reports about the vehicles it tracks, at one instant (SI units)."""

    t: float  # s since the start of the episode
    vehicle_ids: tuple[str, ...]
    position: np.ndarray  # m travelled since t = 0
    lane: np.ndarray  # int, 0 = rightmost
    speed: np.ndarray  # m/s
    gap: np.ndarray  # m bumper to bumper, NaN without a leader within GAP_RANGE
    leader_speed: np.ndarray  # m/s, NaN without a leader
    collided: np.ndarray  # bool, in a collision during the step that led here (SUMO: as the one that ran into the other)
    #: The lane-exists and neighbour columns (:data:`~driverstyle.types.LANE_CHANGE_COLUMNS`
    #: but ``lane_change``), one array each, where the adapter records them (lane_changing).
    neighbours: dict[str, np.ndarray] | None = None
    #: bool per vehicle: whether a lane-change request now would be taken (highway-env: not while
    #: a change is under way, its target lane not yet its lane); None: always (SUMO's changes
    #: take one step).
    lane_change_ready: np.ndarray | None = None


#: A controller maps the tracked vehicles' state to their accelerations (m/s²).
Controller = Callable[[FollowerState], np.ndarray]


class Simulator(ABC):
    """A simulator adapter: a context manager whose :meth:`close` may be called any number of times."""

    name: str  # the table's ``source``
    dt: float  # s

    @abstractmethod
    def reset(self, spec: EpisodeSpec, *, tracked: tuple[str, ...] = ("ego",), controlled: bool = False) -> FollowerState:
        """Start the episode ``spec``; report the ``tracked`` vehicles at t = 0.

        With ``controlled`` the tracked vehicles take their accelerations from :meth:`step` and
        nothing in the simulator overrides them; otherwise the simulator's own models drive.
        """

    @abstractmethod
    def step(self, accel: np.ndarray | None = None) -> FollowerState:
        """Advance by ``dt``, applying ``accel`` (m/s², one per tracked vehicle) when controlled."""

    def request_lane_changes(self, directions: np.ndarray) -> None:
        """Ask for discretionary lane changes of the controlled tracked vehicles this step, one
        value each: +1 left, −1 right, 0 none (a learned lane-change decision). The simulator
        executes a change only where it is safe; adapters that cannot apply them raise."""
        raise SimulationError(f"the {self.name} adapter cannot apply learned lane-change decisions")

    @abstractmethod
    def close(self) -> None:
        """Release the simulator. Idempotent."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_episode(
    sim: Simulator,
    spec: EpisodeSpec,
    *,
    tracked: tuple[str, ...] = ("ego",),
    controller: Controller | None = None,
) -> pd.DataFrame:
    """Run ``spec`` for its duration and return the tracked vehicles' rows.

    ``accel`` is the executed acceleration, (speed[t+dt] − speed[t]) / dt, so the contract
    speed[t+dt] = max(0, speed[t] + accel[t]·dt) holds whoever drove. A vehicle that collides is
    recorded up to the row whose step ended in the collision (``collision`` True) and dropped.
    """
    n_steps = int(round(spec.duration / sim.dt))
    state = sim.reset(spec, tracked=tracked, controlled=controller is not None)
    alive = np.ones(len(tracked), dtype=bool)
    columns: dict[str, list] = {k: [] for k in ("vehicle", "t", "position", "lane", "speed", "gap", "leader_speed", "accel", "collision")}
    extra: dict[str, list] = {}  # the lane-change columns, where the adapter reports neighbours
    for _ in range(n_steps):
        accel = None if controller is None else np.asarray(controller(state), dtype=float)
        # A controller with learned lane changes decides them on the same state, where the
        # adapter reports the neighbours (the lane_changing scenario).
        decide = getattr(controller, "lane_changes", None)
        if decide is not None and state.neighbours is not None:
            directions = decide(state)
            if directions is not None:
                sim.request_lane_changes(np.asarray(directions, dtype=np.int64))
        nxt = sim.step(accel)
        keep = np.flatnonzero(alive)
        columns["vehicle"].extend(np.asarray(tracked)[keep])
        columns["t"].extend(np.full(keep.size, state.t))
        for name in ("position", "lane", "speed", "leader_speed"):
            columns[name].extend(getattr(state, name)[keep])
        # A collision shows as overlap in the next state; the row before it carries the flag.
        columns["gap"].extend(np.maximum(state.gap[keep], 0.0))
        columns["accel"].extend((nxt.speed[keep] - state.speed[keep]) / sim.dt)
        columns["collision"].extend(nxt.collided[keep])
        if state.neighbours is not None:
            from driverstyle.lanes import lane_change_direction  # lanes builds on this module

            # The lane-change columns: the decision is the step's, as accel is (the row before
            # the one whose lane differs), then the neighbours the decision was taken among.
            extra.setdefault(LANE_CHANGE_COLUMN, []).extend(lane_change_direction(state.lane[keep], nxt.lane[keep]))
            for name, values in state.neighbours.items():
                extra.setdefault(name, []).extend(values[keep])
        alive &= ~nxt.collided
        state = nxt
        if not alive.any():
            break
    columns.update(extra)
    frame = pd.DataFrame(columns)
    frame["t"] = np.round(frame["t"].to_numpy(dtype=float), 9)
    frame["lane"] = frame["lane"].astype("int64")
    return frame
