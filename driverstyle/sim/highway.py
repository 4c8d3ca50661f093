"""The highway-env adapters: a driverstyle :class:`~driverstyle.scenario.EpisodeSpec` in ``highway-v0``.

Two modes. :class:`NativeHighwaySim` runs the episode as highway-env drives it (its
``IDMVehicle`` traffic, its kinematics at its own simulation frequency, its neighbour search;
see its docstring): the cross-simulator comparison. :class:`HighwaySim`, the matched mode and the
control, is documented below: highway-env (``HighwayEnv``, the class behind
``gymnasium.make("highway-v0")``) runs the episode: its road, its vehicles, its loop
(``env.step`` → ``road.act`` → ``road.step``), its MOBIL, its lateral steering controller and
bicycle kinematics, and its rectangle collision check. The adapter builds the scene from the spec
and, where highway-env's defaults differ from SUMO, swaps in SUMO's behaviour so that an expert
driven in both simulators drives the same.

Set-up (every choice, with its reason)
--------------------------------------
- Road: ``lanes`` straight parallel lanes of ``edge_length`` m along +x, lane width 4 m, speed
  limit ``scenario.speed_limit`` (``HighwayEnv._create_road`` hard-codes 30 m/s and 10 km, so the
  adapter builds the network itself). highway-env numbers lanes from the left (``LANE_RIGHT`` is
  id + 1): driverstyle lane ``k`` (0 = rightmost) is highway-env lane ``lanes − 1 − k``.
- Vehicles: the spec's, at its lanes, speeds and positions. highway-env places a vehicle by its
  centre, driverstyle by its front bumper: centre = front − length/2. ``vehicles_count`` is 0 and
  ``randomize_behavior`` is never called (the adapter creates every vehicle itself).
- Frequencies: ``simulation_frequency`` = ``policy_frequency`` = 1/dt, so one ``env.step`` is one
  simulator step. highway-env's frequencies are whole Hz: a dt that is not 1/n s (e.g. 0.3 s) is
  refused with :class:`~driverstyle.types.SimulationError`.
- Ego action: ``ContinuousAction(longitudinal=True, lateral=False)`` with ``acceleration_range``
  :data:`ACCEL_RANGE` = [−9, 5] m/s² (−9 is SUMO's emergency deceleration, our vTypes' limit; +5
  is well above the built-in styles' IDM ``a``, ≤ 2.8 m/s²; ``accel_range=`` widens it). :meth:`HighwaySim.step` maps m/s² into highway-env's
  [−1, 1] and highway-env maps it back (exact to ~1e-15 m/s²); commands outside the range are
  clipped by highway-env (``clip=True``) and counted in :attr:`HighwaySim.clipped_commands`.
  Several tracked vehicles use ``MultiAgentAction`` over the same ``ContinuousAction``.
- Observation: ``AttributesObservation`` with no attributes (nothing is computed; driverstyle
  reads the vehicles, not highway-env's observation); no rendering.

Where highway-env differs from SUMO, and what the adapter does about it
-----------------------------------------------------------------------
1. IDM law. highway-env's ``IDMVehicle`` uses class-level parameters (a = 3, b = 5, T = 1.5,
   s0 = 10 m including a vehicle length), an unclipped dynamic gap term and centre-to-centre
   distances, and clips the result at ±6 m/s². Every vehicle here is driven by SUMO's IDM update
   :func:`~driverstyle.idm.sumo_idm_next_speed` with its own spec parameters (a, b, T, s0, v0, δ)
   and the bumper-to-bumper gap; MOBIL's predictions use :func:`~driverstyle.idm.idm_accel` with
   each predicted vehicle's own parameters (as :mod:`driverstyle.sim.mobil` does for SUMO).
2. Integration. highway-env moves a vehicle with its old speed, then updates the speed (forward
   Euler) and lets speeds go negative (``MIN_SPEED`` −40). SUMO updates the speed first and moves
   with the new one. Here: speed[t+dt] = max(0, speed[t] + a·dt) (the table contract; IDM vehicles
   take SUMO's next speed directly), then position += speed[t+dt]·dt along the heading.
3. Update order. Both are synchronous: every vehicle decides on the state at t, then all move.
   The adapter's vectorised IDM pass reads one snapshot of the road taken at the start of
   ``road.act`` (``Road.neighbour_vehicles`` is replaced by a vectorised equivalent over the same
   snapshot: same lane membership, margin 1 m, same front/rear rule).
4. Speed caps. highway-env caps at ``MAX_SPEED`` 40 m/s and clips IDM to the lane's speed limit;
   SUMO caps at the vehicle's v0 only. Here v0 is the only cap (the speed limit is informative).
5. Leader replay. The vehicle ``leader`` takes ``spec.leader_speeds[k+1]`` as its speed at step
   k + 1, like SUMO's ``setSpeed`` with speed mode 0.
6. Crashes. highway-env pushes colliding vehicles apart and brakes them to a stop; SUMO (with
   ``collision.action="warn"``) lets them drive on. Here they drive on; a tracked vehicle's
   ``collided`` is highway-env's rectangle test in that step (``crashed`` is cleared each step).
   Only the tracked vehicles check collisions (as ``highway-fast-v0`` does for the others).
7. MOBIL schedule. highway-env decides when its timer exceeds ``LANE_CHANGE_DELAY``, timers
   starting at (x + y)·π mod delay and the period drifting with float sums (1.1 s at 10 Hz). Here
   each vehicle decides exactly every ``decision_interval`` s at SumoSim's seeded phases. Politeness,
   threshold and safe braking are the scenario's :class:`~driverstyle.scenario.MobilParams`; the
   ego and the leader never change lanes.

Effect, on the 60-s expert leader replay of ``tests/test_highway.py`` (a 15–30 m/s sinusoid and a
−6 m/s² brake to 2 m/s): :class:`NativeHighwaySim` (highway-env's own ``IDMVehicle`` with the
expert's parameters, s0 + length as its ``DISTANCE_WANTED``, at 20 Hz) ends 1.86 m RMSE from
SUMO's follower gap; this adapter 3e-15 m.

What cannot be matched (README section)
---------------------------------------
- Lane changes take time in highway-env (a steering controller, ~2–3 s for a 4 m lane) and are
  instantaneous in SUMO. Meanwhile the changer's longitudinal progress is speed·cos(heading)·dt
  (slightly less than SUMO's), it brakes for the leaders of both lanes (highway-env's rule), it
  counts as a vehicle of both lanes for followers while within 3 m of a lane's centre, and it
  stays in its old lane (index, reported lane) until it is closer to the new lane's centre.
- MOBIL details: highway-env examines the left lane then the right one and keeps the last that
  passes (SumoSim keeps the larger incentive), does not check the changer's own braking, skips
  vehicles slower than 1 m/s, and aborts a change when another vehicle merges into the same lane
  nearby (SumoSim accepts simultaneous changes one at a time, largest incentive first). So the
  background's lane changes, hence cut-ins in front of the ego, differ between the simulators.
- Collisions are rectangle overlaps in highway-env (a lateral overlap during a lane change
  counts) and same-lane negative gaps in SUMO.
- Vehicles leaving the road: SUMO removes a vehicle at the end of the edge, highway-env lets it
  drive on past the lane's end. Episodes stay within ``Scenario.max_duration``.
"""

from __future__ import annotations

import functools
import math
from types import SimpleNamespace

import numpy as np

from driverstyle.idm import idm_accel, idm_desired_gap, sumo_idm_next_speed
from driverstyle.lanes import road_neighbour_features
from driverstyle.scenario import EpisodeSpec, MobilParams, Scenario, VehicleSpec
from driverstyle.sim.base import LANE_CHANGE_HOLD, FollowerState, Simulator
from driverstyle.sim.sumo import LANE_CHANGE_MODE_LEARNED
from driverstyle.types import GAP_RANGE, DriverstyleError, IDMParams, SimulationError

#: Acceleration range (m/s²) of the ego's ``ContinuousAction``: SUMO's emergency deceleration to
#: above any IDM maximum acceleration of the built-in styles.
ACCEL_RANGE: tuple[float, float] = (-9.0, 5.0)
LANE_WIDTH = 4.0  # m, highway-env's StraightLane.DEFAULT_WIDTH
LANE_MARGIN = 1.0  # m beyond half a lane width where highway-env's neighbour search still sees a vehicle
_IDM_FIELDS = ("accel", "decel", "tau", "min_gap", "desired_speed", "delta")
_MOBIL_PHASE_KEY = 0x4D4F42  # SumoSim's stream key for the MOBIL decision phases
_NODES = ("0", "1")  # highway-env's node names of a straight road


#: highway-env's meta-actions (DiscreteMetaAction's labels) for a learned decision: +1 left, −1 right.
META_ACTIONS = {1: "LANE_LEFT", -1: "LANE_RIGHT"}


#: Whether SUMO checks a learned request's safe gaps (LC2013's, lane-change mode bits 8-9 = 11)
#: or only that it causes no immediate collision (bits 8-9 = 01): highway-env applies the same.
SUMO_CHECKS_SAFE_GAPS = (LANE_CHANGE_MODE_LEARNED >> 8) & 0b11 == 0b11


def lane_change_is_safe(*, speed: float, idm: IDMParams, lead: tuple[float, float] | None,
                        lag: tuple[float, float, IDMParams] | None, safe_gaps: bool = SUMO_CHECKS_SAFE_GAPS) -> bool:
    """The safety rule of a learned lane change in highway-env (whose ``MDPVehicle`` has none),
    the one place it is decided: SUMO's own check of the same request, as
    :data:`~driverstyle.sim.sumo.LANE_CHANGE_MODE_LEARNED` sets it (``safe_gaps``).

    - ``safe_gaps`` (bits 8-9 = 11, LC2013's safe gaps, for IDM vehicles
      ``MSCFModel_IDM::getSecureGap`` plus the minGap): the gap to the target lane's new leader
      must be at least the changer's IDM desired gap behind it, and the gap to its new follower
      at least that follower's desired gap behind the changer
      (:func:`~driverstyle.idm.idm_desired_gap`: s0 + max(0, v·T + v·Δv/(2√(ab))), each vehicle
      with its own parameters). At s = s* the IDM's interaction term is a, so the new follower
      need not brake harder than about its ``a``, nor the changer.
    - otherwise (bits 8-9 = 01, no immediate collision): both gaps positive (nobody alongside).

    A vehicle alongside (a negative gap) always blocks. ``speed`` (m/s) and ``idm``: the
    changer's; ``lead``: (gap m bumper to bumper, speed m/s) of the new leader, ``lag``: (gap m,
    speed m/s, IDM parameters) of the new follower; None where the target lane has no such
    vehicle (at any distance).
    """
    if lead is not None:
        gap, lead_speed = lead
        if not (gap >= idm_desired_gap(speed, lead_speed, accel=idm.accel, decel=idm.decel, tau=idm.tau, min_gap=idm.min_gap)
                if safe_gaps else gap > 0.0):
            return False
    if lag is not None:
        gap, lag_speed, p = lag
        if not (gap >= idm_desired_gap(lag_speed, speed, accel=p.accel, decel=p.decel, tau=p.tau, min_gap=p.min_gap)
                if safe_gaps else gap > 0.0):
            return False
    return True


def _frequency(dt: float) -> int:
    """highway-env's frequency (Hz) for a step of ``dt`` s; it must be a whole number."""
    hz = 1.0 / dt if dt > 0 else math.inf
    if not math.isfinite(hz) or abs(hz - round(hz)) > 1e-6:
        raise SimulationError(f"highway-env steps at a whole number of Hz: a {dt} s step ({hz:.4g} Hz) cannot be matched")
    return int(round(hz))


@functools.cache
def _highway() -> SimpleNamespace:
    """Import highway-env (1.3 s, pulls in pygame) on first use and build the adapter's classes."""
    from highway_env.envs.highway_env import HighwayEnv
    from highway_env.road.lane import AbstractLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.controller import ControlledVehicle
    from highway_env.vehicle.kinematics import Vehicle

    def lane_keeping_steering(vehicle) -> float:
        """ControlledVehicle's steering (rad, clipped as its act clips it) towards the centre line
        of ``vehicle.target_lane_index``; exactly 0 on that line at heading 0."""
        if (vehicle.lane_index == vehicle.target_lane_index and vehicle.heading == 0.0
                and vehicle.position[1] == vehicle.target_lane_index[2] * LANE_WIDTH):
            return 0.0
        return float(np.clip(vehicle.steering_control(vehicle.target_lane_index),
                             -vehicle.MAX_STEERING_ANGLE, vehicle.MAX_STEERING_ANGLE))

    class SpecRoad(Road):
        """highway-env's road of straight parallel lanes (lane k along y = k·W from x = 0), whose
        local lane coordinates are (x, y − k·W); neighbour queries are vectorised over a snapshot
        of the vehicles taken once per step, before anybody acts."""

        def __init__(self, *, network, np_random, dt: float, idm: dict[str, np.ndarray],
                     leader_speeds: tuple[float, ...] | None, due_at: np.ndarray, interval: float) -> None:
            super().__init__(network=network, np_random=np_random, record_history=False)
            self.dt = dt
            self.idm = idm
            self.leader_speeds = leader_speeds
            self.due_at = due_at  # s, each vehicle's next MOBIL decision (inf: never)
            self.interval = interval
            self.k = 0  # steps done
            self.lane_changes = 0  # lane changes started (MOBIL decisions to change)
            self.lane_length = network.get_lane((*_NODES, 0)).length
            self._stale = True

        def snapshot(self) -> None:
            if not self._stale:
                return
            vs = self.vehicles
            self.x = np.array([v.position[0] for v in vs])
            self.y = np.array([v.position[1] for v in vs])
            self.speed = np.array([v.speed for v in vs])
            self.length = np.array([v.LENGTH for v in vs])
            self.lane = np.array([v.lane_index[2] for v in vs])
            n_lanes = len(self.network.graph[_NODES[0]][_NODES[1]])
            centre = np.arange(n_lanes)[:, None] * LANE_WIDTH
            # highway-env's Lane.on_lane(margin=1): |lateral| ≤ W/2 + 1 and within the lane's length.
            along = (-AbstractLane.VEHICLE_LENGTH <= self.x) & (self.x < self.lane_length + AbstractLane.VEHICLE_LENGTH)
            self.on_lane = (np.abs(self.y[None, :] - centre) <= LANE_WIDTH / 2 + LANE_MARGIN) & along[None, :]
            self._accel_table = None
            self._stale = False

        def gap(self, follower, leader):
            """Bumper-to-bumper gap (m) between vehicle indices (arrays broadcast): highway-env's
            centre-to-centre lane distance less both half lengths."""
            return self.x[leader] - self.x[follower] - (self.length[leader] + self.length[follower]) / 2

        def next_speed(self, follower: int, leader: int) -> float:
            """SUMO's IDM speed (m/s) at t + dt of vehicle ``follower`` behind ``leader`` (−1: none)."""
            gap, lead_speed = (self.gap(follower, leader), self.speed[leader]) if leader >= 0 else (math.inf, math.nan)
            own = {k: v[follower] for k, v in self.idm.items()}
            return float(sumo_idm_next_speed(self.speed[follower], gap, lead_speed, dt=self.dt, **own))

        def idm_accel(self, ego: int, front: int) -> float:
            """IDM acceleration (m/s²) of vehicle ``ego`` behind vehicle ``front`` (−1: none), with
            the ego's own parameters and the bumper-to-bumper gap, at the snapshot's instant.
            MOBIL asks for many pairs one by one; all pairs are computed at once on the first ask."""
            self.snapshot()
            if self._accel_table is None:
                everybody = np.arange(len(self.vehicles))
                own = {k: v[:, None] for k, v in self.idm.items()}
                self._accel_table = (
                    idm_accel(self.speed[:, None], self.gap(everybody[:, None], everybody), self.speed[None, :], **own),  # [ego, front]
                    idm_accel(self.speed, np.inf, np.nan, **self.idm),  # free road
                )
            behind, free = self._accel_table
            return float(behind[ego, front] if front >= 0 else free[ego])

        def _front_rear(self, i: int, lane: int) -> tuple[int, int]:
            on = self.on_lane[lane].copy()
            on[i] = False
            s, x = self.x[i], self.x
            front = np.flatnonzero(on & (x >= s))
            rear = np.flatnonzero(on & (x < s))
            f = int(front[np.argmin(x[front])]) if front.size else -1
            r = int(rear[np.argmax(x[rear])]) if rear.size else -1
            return f, r

        def neighbour_vehicles(self, vehicle, lane_index=None):
            """``Road.neighbour_vehicles`` (preceding, following) on this network, vectorised."""
            lane_index = lane_index or vehicle.lane_index
            self.snapshot()
            f, r = self._front_rear(vehicle.slot, lane_index[2])
            return (self.vehicles[f] if f >= 0 else None), (self.vehicles[r] if r >= 0 else None)

        def leaders(self) -> tuple[np.ndarray, np.ndarray]:
            """Every vehicle's preceding vehicle in its own lane (index, −1: none) and the
            bumper-to-bumper gap to it (m, inf: none)."""
            self.snapshot()
            n = len(self.vehicles)
            dx = self.x[None, :] - self.x[:, None]  # [follower, leader], centre to centre
            ok = self.on_lane[self.lane] & (dx >= 0) & ~np.eye(n, dtype=bool)
            dx = np.where(ok, dx, np.inf)
            lead = np.argmin(dx, axis=1)
            found = np.isfinite(dx[np.arange(n), lead])
            return np.where(found, lead, -1), np.where(found, self.gap(np.arange(n), lead), np.inf)

        def act(self) -> None:
            self.snapshot()
            lead, gap = self.leaders()
            # SUMO's IDM for everybody at once, on the state at t; only IDM-driven vehicles use it.
            self.idm_next = sumo_idm_next_speed(
                self.speed, gap, self.speed[np.maximum(lead, 0)], dt=self.dt, **self.idm
            )
            t = self.k * self.dt
            self.due = self.due_at <= t + 1e-9  # SumoSim's schedule test
            self.due_at[self.due] += self.interval
            for v in self.vehicles:
                v.crashed = False  # collided means "in this step", as SUMO reports it
                v.act()

        def step(self, dt: float) -> None:
            vs = self.vehicles
            for v in vs:
                v.step(dt)
            # Road.step's pair loop, restricted to the pairs it would not skip: only the tracked
            # vehicles check collisions (check_collisions), each pair once.
            for v in vs:
                if v.check_collisions:
                    for other in vs:
                        if other is not v and (not other.check_collisions or other.slot > v.slot):
                            v.handle_collisions(other, dt)
            self.k += 1
            self._stale = True

    class SpecVehicle(IDMVehicle):
        """A vehicle of the spec: driven by SUMO's IDM with its own parameters (``idm``), by the
        commands of :meth:`HighwaySim.step` (``command``) or by the replayed speeds (``script``)."""

        def __init__(self, road: SpecRoad, spec: VehicleSpec, *, slot: int, hw_lane: int, mode: str,
                     lane_changes: bool, mobil: MobilParams, check_collisions: bool) -> None:
            self.LENGTH = spec.length  # before RoadObject.__init__, which derives the diagonal from it
            centre = (spec.position - spec.length / 2, hw_lane * LANE_WIDTH)
            super().__init__(road, centre, heading=0.0, speed=spec.speed, enable_lane_change=lane_changes)
            self.slot = slot
            self.mode = mode
            self.next_speed = spec.speed
            self.check_collisions = check_collisions
            self.POLITENESS = mobil.politeness
            self.LANE_CHANGE_MIN_ACC_GAIN = mobil.min_acc_gain
            self.LANE_CHANGE_MAX_BRAKING_IMPOSED = mobil.max_braking_imposed
            self.LANE_CHANGE_DELAY = mobil.decision_interval

        def randomize_behavior(self) -> None:
            pass  # the spec fixes every parameter

        def acceleration(self, ego_vehicle=None, front_vehicle=None, rear_vehicle=None) -> float:
            """IDM acceleration (m/s²) of ``ego_vehicle`` behind ``front_vehicle`` with the ego's
            own parameters and the bumper-to-bumper gap (highway-env's MOBIL calls this)."""
            if ego_vehicle is None:
                return 0.0
            return self.road.idm_accel(ego_vehicle.slot, -1 if front_vehicle is None else front_vehicle.slot)

        def act(self, action: dict | None = None) -> None:
            road = self.road
            if self.mode == "command":
                if action:  # from ContinuousAction; road.act calls again without one
                    self.action = dict(action)
                    return
                self.next_speed = max(0.0, self.speed + self.action["acceleration"] * road.dt)
            elif self.mode == "script":
                ls = road.leader_speeds
                self.next_speed = ls[min(road.k + 1, len(ls) - 1)]
            else:
                self.next_speed = float(road.idm_next[self.slot])
                if self.enable_lane_change:
                    # Decide on SumoSim's schedule: highway-env's MOBIL runs when timer > delay.
                    self.timer = self.LANE_CHANGE_DELAY + 1.0 if road.due[self.slot] else 0.0
                    target = self.target_lane_index
                    self.change_lane_policy()
                    road.lane_changes += self.target_lane_index != target
                if self.lane_index != self.target_lane_index:
                    # While changing, the stricter of both lanes' IDM (IDMVehicle.act's rule).
                    front, _ = road.neighbour_vehicles(self, self.target_lane_index)
                    alt = road.next_speed(self.slot, -1 if front is None else front.slot)
                    self.next_speed = min(self.next_speed, alt)
            # A commanded vehicle steers too once a learned lane change (a meta-action) moved its
            # target lane; on its lane's centre line at heading 0 nobody steers.
            steering = lane_keeping_steering(self) if self.mode in ("idm", "command") else 0.0
            self.action = {"steering": steering, "acceleration": (self.next_speed - self.speed) / road.dt}

        def step(self, dt: float) -> None:
            # SUMO's order: the new speed first, then the move with it (highway-env: the reverse).
            speed = self.next_speed
            steering = self.action["steering"]
            if steering == 0.0 and self.heading == 0.0:
                self.position[0] += speed * dt
            else:
                beta = math.atan(0.5 * math.tan(steering))
                self.position += speed * dt * np.array([math.cos(self.heading + beta), math.sin(self.heading + beta)])
                self.heading += speed * math.sin(beta) / (self.LENGTH / 2) * dt
            self.speed = speed
            self.impact = None  # no push-apart: SUMO lets colliding vehicles drive on
            self.on_state_update()

        def on_state_update(self) -> None:
            # get_closest_lane_index on parallel straight lanes: the nearest centre line (ties low).
            n = len(self.road.network.graph[_NODES[0]][_NODES[1]])
            k = min(max(math.ceil(self.position[1] / LANE_WIDTH - 0.5), 0), n - 1)
            self.lane_index = (*_NODES, k)
            self.lane = self.road.network.graph[_NODES[0]][_NODES[1]][k]

    class SpecEnv(HighwayEnv):
        """``highway-v0`` whose scene is built by :attr:`scene` (``env -> (road, controlled)``)."""

        scene = None

        def _reset(self) -> None:
            if self.scene is None:
                return super()._reset()  # the construction-time reset
            self.road, self.controlled_vehicles = self.scene(self)

    class NativeIDMVehicle(IDMVehicle):
        """highway-env's ``IDMVehicle`` as it is (its IDM, MOBIL, timer, steering and kinematics)
        with the spec's length, position and speed; ``target_speed`` is the spec's v0. With
        ``own_idm`` (an expert the episode tracks) its IDM constants are the spec's instead."""

        def __init__(self, road, spec: VehicleSpec, *, hw_lane: int, lane_changes: bool, own_idm: bool) -> None:
            self.LENGTH = spec.length  # before RoadObject.__init__, which derives the diagonal from it
            centre = (spec.position - spec.length / 2, hw_lane * LANE_WIDTH)
            super().__init__(road, centre, heading=0.0, speed=spec.speed, target_speed=spec.idm.desired_speed,
                             enable_lane_change=lane_changes)
            self.lane_changes_started = 0
            if own_idm:
                # highway-env's IDM: a·(1 − (v/v0)^δ − (d*/d)²), d* = DISTANCE_WANTED + v·T + v·Δv/(2√(ab))
                # with d centre to centre: DISTANCE_WANTED = s0 + own length (highway-env's 5 m + LENGTH).
                idm = spec.idm
                self.COMFORT_ACC_MAX, self.COMFORT_ACC_MIN = idm.accel, -idm.decel
                self.TIME_WANTED, self.DELTA = idm.tau, idm.delta
                self.DISTANCE_WANTED = idm.min_gap + spec.length

        def change_lane_policy(self) -> None:
            before = self.target_lane_index
            super().change_lane_policy()
            if self.target_lane_index not in (before, self.lane_index):
                self.lane_changes_started += 1

    class NativeEgo(ControlledVehicle):
        """The commanded vehicle of a scenario whose ego changes lanes, in native mode:
        ContinuousAction's longitudinal command (held over the sub-steps, as the kinematic
        ``Vehicle`` holds it) and ControlledVehicle's lateral controller, which follows
        ``target_lane_index`` as ``MDPVehicle`` does; a learned lane change sets that index through
        the LANE_LEFT / LANE_RIGHT meta-action (:meth:`HighwaySim.request_lane_changes`).
        ``target_speed`` is the driver's v0, what highway-env's MOBIL predicts it with."""

        def __init__(self, road, spec: VehicleSpec, *, hw_lane: int) -> None:
            self.LENGTH = spec.length
            super().__init__(road, (spec.position - spec.length / 2, hw_lane * LANE_WIDTH), heading=0.0, speed=spec.speed,
                             target_speed=spec.idm.desired_speed)
            self.command = 0.0  # m/s², the last longitudinal command

        def act(self, action: dict | str | None = None) -> None:
            if action:
                self.command = float(action["acceleration"])
            Vehicle.act(self, {"steering": lane_keeping_steering(self), "acceleration": self.command})

    class NativeVehicle(Vehicle):
        """highway-env's kinematic ``Vehicle`` (ContinuousAction's vehicle class) with the spec's
        length, position and speed; driven by the actions :class:`NativeHighwaySim` gives it."""

        def __init__(self, road, spec: VehicleSpec, *, hw_lane: int) -> None:
            self.LENGTH = spec.length
            super().__init__(road, (spec.position - spec.length / 2, hw_lane * LANE_WIDTH), heading=0.0, speed=spec.speed)

    return SimpleNamespace(Env=SpecEnv, Road=SpecRoad, Vehicle=SpecVehicle, RoadNetwork=RoadNetwork, NativeRoad=Road,
                           NativeIDMVehicle=NativeIDMVehicle, NativeVehicle=NativeVehicle, NativeEgo=NativeEgo,
                           ControlledVehicle=ControlledVehicle,
                           default_hz=HighwayEnv.default_config()["simulation_frequency"])


class HighwaySim(Simulator):
    """``car_following``-type scenarios in highway-env, expert dynamics matched to SUMO's (the
    matched mode, a control: SUMO's IDM, update order and neighbour rule swapped in).

    >>> with HighwaySim(scenario) as sim:        # doctest: +SKIP
    ...     table = run_episode(sim, spec)
    """

    name = "highway-env"

    def __init__(self, scenario: Scenario, *, mobil: MobilParams | None = None,
                 accel_range: tuple[float, float] = ACCEL_RANGE) -> None:
        lo, hi = (float(a) for a in accel_range)
        if not lo < 0.0 < hi:
            raise DriverstyleError(f"accel_range must contain 0 (m/s², low < 0 < high), got {accel_range!r}")
        self.scenario = scenario
        self.mobil = mobil or scenario.mobil
        self.dt = scenario.step_length
        self.accel_range = (lo, hi)
        self._hz = _frequency(self.dt)
        self.simulation_hz = self._hz  # highway-env's simulation_frequency (Hz): one sub-step per step
        self.clipped_commands = 0  # commands outside accel_range in the current episode
        self._hw = _highway()
        self._env = self._hw.Env(config=self._config(1))
        self._closed = False

    def _config(self, n_controlled: int) -> dict:
        action = {"type": "ContinuousAction", "longitudinal": True, "lateral": False,
                  "acceleration_range": list(self.accel_range), "clip": True}
        if n_controlled > 1:
            action = {"type": "MultiAgentAction", "action_config": action}
        return {
            "observation": {"type": "AttributesObservation", "attributes": []},
            "action": action,
            "lanes_count": self.scenario.lanes,
            "vehicles_count": 0,
            "controlled_vehicles": n_controlled,
            "simulation_frequency": self.simulation_hz,
            "policy_frequency": self._hz,
            "duration": 1e9,  # s; run_episode decides when to stop
            "show_trajectories": False,
            "offscreen_rendering": True,
        }

    # ----------------------------------------------------------------------------------------

    def reset(self, spec: EpisodeSpec, *, tracked: tuple[str, ...] = ("ego",), controlled: bool = False) -> FollowerState:
        if self._closed:
            raise DriverstyleError("this HighwaySim is closed")
        _frequency(spec.step_length)
        if abs(spec.step_length - self.dt) > 1e-9:
            raise SimulationError(f"episode step {spec.step_length} s differs from the scenario's {self.dt} s")
        ids = [v.vehicle_id for v in spec.vehicles]
        self._tracked = tuple(tracked)
        for vid in self._tracked:
            if vid not in ids:
                raise SimulationError(f"tracked vehicle {vid!r} is not in the episode")
        for v in spec.vehicles:
            if not 0 <= v.lane < self.scenario.lanes:
                raise SimulationError(f"vehicle {v.vehicle_id!r} in lane {v.lane}: the road has lanes 0..{self.scenario.lanes - 1}")
        self._controlled = controlled
        self.clipped_commands = 0
        self._requests: dict[int, tuple[int, float]] = {}  # tracked vehicle → (direction, held until t s)
        self.lane_change_requests = 0  # learned lane changes requested in the current episode
        self.learned_lane_changes = 0  # ... executed (the meta-action given)
        self.refused_lane_changes = 0  # ... never safe within LANE_CHANGE_HOLD s, dropped
        self._env.scene = functools.partial(self._build, spec)
        self._env.reset(seed=int(spec.seed) % 2**31, options={"config": self._config(len(self._tracked))})
        self._vehicles = self._env.controlled_vehicles
        self._start = np.array([v.position[0] for v in self._vehicles])
        return self._follower_state()

    def _build(self, spec: EpisodeSpec, env) -> tuple:
        hw, n_lanes = self._hw, self.scenario.lanes
        network = hw.RoadNetwork.straight_road_network(
            n_lanes, length=self.scenario.edge_length, speed_limit=self.scenario.speed_limit, nodes_str=_NODES
        )
        n = len(spec.vehicles)
        idm = {k: np.array([getattr(v.idm, k) for v in spec.vehicles], dtype=float) for k in _IDM_FIELDS}
        lane_changes = np.array([v.lane_changes and v.vehicle_id not in self._tracked for v in spec.vehicles], dtype=bool)
        # SumoSim's decision phases: each vehicle every decision_interval s from a seeded phase.
        phases = np.random.default_rng([spec.seed, _MOBIL_PHASE_KEY]).uniform(0.0, self.mobil.decision_interval, n)
        road = hw.Road(network=network, np_random=env.np_random, dt=self.dt, idm=idm, leader_speeds=spec.leader_speeds,
                       due_at=np.where(lane_changes, phases, np.inf), interval=self.mobil.decision_interval)
        for slot, v in enumerate(spec.vehicles):
            tracked = v.vehicle_id in self._tracked
            if tracked and self._controlled:
                mode = "command"
            elif v.vehicle_id == "leader" and spec.leader_speeds is not None:
                mode = "script"
            else:
                mode = "idm"
            road.vehicles.append(hw.Vehicle(
                road, v, slot=slot, hw_lane=n_lanes - 1 - v.lane, mode=mode, lane_changes=bool(lane_changes[slot]),
                mobil=self.mobil, check_collisions=tracked,
            ))
            road.vehicles[-1].spec_idm = v.idm  # what lane_change_is_safe weighs
        ids = [v.vehicle_id for v in spec.vehicles]
        return road, [road.vehicles[ids.index(vid)] for vid in self._tracked]  # step()'s action order

    def _follower_state(self) -> FollowerState:
        road = self._env.road
        road.snapshot()
        lead, gap = road.leaders()
        slots = np.array([v.slot for v in self._vehicles])
        lead, gap = lead[slots], gap[slots]
        near = (lead >= 0) & (gap <= GAP_RANGE)
        x = road.x[slots]
        return FollowerState(
            t=round(road.k * self.dt, 9),
            vehicle_ids=self._tracked,
            position=x - self._start,
            lane=self.scenario.lanes - 1 - road.lane[slots],
            speed=road.speed[slots],
            gap=np.where(near, gap, np.nan),
            leader_speed=np.where(near, road.speed[np.maximum(lead, 0)], np.nan),
            collided=np.array([v.crashed for v in self._vehicles], dtype=bool),
            neighbours=self._neighbours(road.vehicles, slots),
            lane_change_ready=self._lane_change_ready(),
        )

    def _lane_change_ready(self) -> np.ndarray | None:
        """Per tracked vehicle, whether :meth:`request_lane_changes` would take a request now
        (None where the scenario's ego keeps its lane: its vehicles do not steer between lanes)."""
        if not self.scenario.ego_lane_changes:
            return None
        return np.array([v.lane_index == v.target_lane_index for v in self._vehicles], dtype=bool)

    def _neighbours(self, vehicles, rows: np.ndarray) -> dict[str, np.ndarray] | None:
        """The lane-change columns of the tracked vehicles ``rows`` (indices into ``vehicles``,
        the road's), from highway-env's own state, where the scenario's ego changes lanes: every
        vehicle's lane is highway-env's (its closest lane, in the table's numbering), its front
        bumper its centre + length/2 along x (:func:`driverstyle.lanes.road_neighbour_features`,
        SUMO's conventions)."""
        if not self.scenario.ego_lane_changes:
            return None
        return road_neighbour_features(
            lane=np.array([self.scenario.lanes - 1 - v.lane_index[2] for v in vehicles]),
            position=np.array([v.position[0] + v.LENGTH / 2 for v in vehicles]),
            length=np.array([v.LENGTH for v in vehicles]), speed=np.array([v.speed for v in vehicles]),
            rows=rows, lanes=self.scenario.lanes,
        )

    def _t(self) -> float:
        """s since the start of the episode."""
        return self._env.road.k * self.dt

    def request_lane_changes(self, directions: np.ndarray) -> None:
        """Learned lane-change decisions of the controlled tracked vehicles (+1 left, −1 right, 0
        none), SumoSim's semantics: a request is held :data:`LANE_CHANGE_HOLD` s and executed at
        the first step where :func:`lane_change_is_safe` holds, by highway-env's LANE_LEFT /
        LANE_RIGHT meta-action (ControlledVehicle's: the target lane index, which the steering
        controller then follows over ~2–3 s). A vehicle already changing lanes (its target lane
        not yet its lane) takes no new request; one towards a lane that is not there is ignored."""
        if not self._controlled:
            raise SimulationError("request_lane_changes() is for controlled episodes (reset(..., controlled=True))")
        if len(directions) != len(self._tracked):
            raise SimulationError(f"request_lane_changes() needs one direction per tracked vehicle ({len(self._tracked)})")
        t, ready = self._t(), self._lane_change_ready()
        for i, (vehicle, d) in enumerate(zip(self._vehicles, np.asarray(directions, dtype=np.int64))):
            if not d or (ready is not None and not ready[i]):
                continue
            if not 0 <= self.scenario.lanes - 1 - vehicle.lane_index[2] + int(np.sign(d)) < self.scenario.lanes:
                continue
            self.lane_change_requests += 1
            self._requests[i] = (int(np.sign(d)), t + LANE_CHANGE_HOLD)

    def _execute_lane_changes(self) -> None:
        """The held requests that are safe now become meta-actions; expired ones are dropped."""
        if not self._requests:
            return
        road, t = self._env.road, self._t()
        for i, (d, until) in list(self._requests.items()):
            vehicle = self._vehicles[i]
            target = (*vehicle.lane_index[:2], vehicle.lane_index[2] - d)  # highway-env counts lanes from the left
            front, rear = road.neighbour_vehicles(vehicle, target)
            x, half = vehicle.position[0], vehicle.LENGTH / 2  # centre, m
            safe = lane_change_is_safe(
                speed=vehicle.speed, idm=vehicle.spec_idm,
                # Bumper-to-bumper gaps along the road (centre distance less both half lengths).
                lead=None if front is None else (front.position[0] - x - front.LENGTH / 2 - half, front.speed),
                lag=None if rear is None else (x - rear.position[0] - rear.LENGTH / 2 - half, rear.speed, rear.spec_idm),
            )
            if safe:
                self._hw.ControlledVehicle.act(vehicle, META_ACTIONS[d])
                self.learned_lane_changes += vehicle.target_lane_index != vehicle.lane_index
                del self._requests[i]
            elif t + 1e-9 >= until:
                self.refused_lane_changes += 1
                del self._requests[i]

    def step(self, accel: np.ndarray | None = None) -> FollowerState:
        action = self._action(accel)
        self._execute_lane_changes()
        self._env.step(action)
        return self._follower_state()

    def _command(self, a: np.ndarray) -> np.ndarray:
        """The accelerations (m/s²) the tracked vehicles are given for commands ``a``."""
        return a

    def _action(self, accel: np.ndarray | None):
        """highway-env's ContinuousAction input for the commands ``accel`` (m/s², one per tracked
        vehicle), counting clips; None when the simulator's own models drive."""
        if not self._controlled:
            return None
        if accel is None or len(accel) != len(self._tracked):
            raise SimulationError(f"step() needs one acceleration per tracked vehicle ({len(self._tracked)})")
        a = self._command(np.asarray(accel, dtype=float))
        lo, hi = self.accel_range
        self.clipped_commands += int(np.count_nonzero((a < lo) | (a > hi)))
        # m/s² → highway-env's [-1, 1]; ContinuousAction maps it back with utils.lmap.
        scaled = -1.0 + 2.0 * (a - lo) / (hi - lo)
        return scaled[:1] if len(a) == 1 else tuple(scaled[i : i + 1] for i in range(len(a)))

    @property
    def lane_changes(self) -> int:
        """Background lane changes started in the current episode (SumoSim's counterpart)."""
        road = getattr(self._env, "road", None)
        return getattr(road, "lane_changes", 0)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._env.close()


class NativeHighwaySim(HighwaySim):
    """``car_following``-type scenarios in highway-env as highway-env drives them.

    Nothing of SUMO's is swapped in (the control experiment is :class:`HighwaySim`):

    - background traffic (and the free leader) is highway-env's own ``IDMVehicle``: its class-level
      IDM (a 3, b 5 m/s², T 1.5 s, 10 m centre to centre, δ from ``randomize_behavior``, seeded by
      the episode), its clip at ±6 m/s² and to the lane's speed limit, its MOBIL (politeness 0,
      0.2 m/s², 2 m/s², its own timers) and its lane-change steering; only the desired speed
      (``target_speed``) is the spec's v0. A tracked vehicle that nobody commands (an expert)
      is an ``IDMVehicle`` with the spec's own a, b, T, s0 + length, δ and v0;
    - kinematics: highway-env's ``Vehicle.step`` (the bicycle model: move with the old speed, then
      speed += a·dt) at :attr:`simulation_hz`, the smallest multiple of the policy's 1/dt at or
      above highway-v0's default simulation frequency (15 Hz; 20 Hz for 0.1-s steps);
    - neighbours: ``Road.neighbour_vehicles`` (the table's gap is its ``lane_distance_to`` less
      both half lengths); collisions: ``Road.step``'s rectangle test, its push-apart and crashed
      vehicles braking to a stop; as in ``highway-fast-v0`` only the tracked vehicles check;
    - the commanded ego is ContinuousAction's ``Vehicle`` (longitudinal only, range
      ``accel_range``), held over the sub-steps. Its one deviation: a command is floored at
      −speed/dt, so it stops rather than reverses (highway-env's ``MIN_SPEED`` is −40 m/s; the
      table's speeds are ≥ 0); :attr:`floored_commands` counts the floors;
    - leader replay: the leader is a ``Vehicle`` whose acceleration each step is
      (recorded speed at t + dt − its speed) / dt, integrated by highway-env like any other.
    """

    name = "highway-env-native"

    def __init__(self, scenario: Scenario, *, accel_range: tuple[float, float] = ACCEL_RANGE) -> None:
        super().__init__(scenario, accel_range=accel_range)
        self.simulation_hz = self._hz * max(1, math.ceil(self._hw.default_hz / self._hz))
        self.floored_commands = 0

    def reset(self, spec: EpisodeSpec, *, tracked: tuple[str, ...] = ("ego",), controlled: bool = False) -> FollowerState:
        self._k = 0
        self._replay = None
        self.floored_commands = 0
        return super().reset(spec, tracked=tracked, controlled=controlled)

    def _build(self, spec: EpisodeSpec, env) -> tuple:
        hw, n_lanes = self._hw, self.scenario.lanes
        network = hw.RoadNetwork.straight_road_network(
            n_lanes, length=self.scenario.edge_length, speed_limit=self.scenario.speed_limit, nodes_str=_NODES
        )
        road = hw.NativeRoad(network=network, np_random=env.np_random, record_history=False)
        for v in spec.vehicles:
            tracked, hw_lane = v.vehicle_id in self._tracked, n_lanes - 1 - v.lane
            if tracked and self._controlled and self.scenario.ego_lane_changes:
                vehicle = hw.NativeEgo(road, v, hw_lane=hw_lane)
            elif tracked and self._controlled:
                # Longitudinal only, as before the lane-change head: highway-env's kinematic
                # Vehicle (no target_speed: highway-env's MOBIL predicts it braking hard, so no
                # background vehicle changes into the lane right in front of it).
                vehicle = hw.NativeVehicle(road, v, hw_lane=hw_lane)
            elif v.vehicle_id == "leader" and spec.leader_speeds is not None:
                vehicle = hw.NativeVehicle(road, v, hw_lane=hw_lane)
                self._replay = (vehicle, spec.leader_speeds)
            else:
                vehicle = hw.NativeIDMVehicle(road, v, hw_lane=hw_lane, lane_changes=v.lane_changes and not tracked, own_idm=tracked)
                if not tracked:
                    vehicle.randomize_behavior()  # HighwayEnv._create_vehicles does this for its traffic
            # highway-fast-v0's rule: only the tracked vehicles check collisions (the background's
            # pair tests would cost a third of the run and nothing here reads them).
            vehicle.check_collisions = tracked
            vehicle.spec_idm = v.idm  # what lane_change_is_safe weighs (SUMO's check, the spec's parameters)
            road.vehicles.append(vehicle)
        ids = [v.vehicle_id for v in spec.vehicles]
        return road, [road.vehicles[ids.index(vid)] for vid in self._tracked]

    def _follower_state(self) -> FollowerState:
        road, n = self._env.road, len(self._vehicles)
        gap, lead_speed = np.full(n, np.nan), np.full(n, np.nan)
        for i, v in enumerate(self._vehicles):
            front, _ = road.neighbour_vehicles(v)
            if front is not None:
                g = v.lane_distance_to(front) - (front.LENGTH + v.LENGTH) / 2
                if g <= GAP_RANGE:
                    gap[i], lead_speed[i] = g, front.speed
        return FollowerState(
            t=round(self._k * self.dt, 9),
            vehicle_ids=self._tracked,
            position=np.array([v.position[0] for v in self._vehicles]) - self._start,
            lane=np.array([self.scenario.lanes - 1 - v.lane_index[2] for v in self._vehicles]),
            speed=np.array([v.speed for v in self._vehicles]),
            gap=gap,
            leader_speed=lead_speed,
            collided=np.array([v.crashed for v in self._vehicles], dtype=bool),
            neighbours=self._neighbours(road.vehicles, np.array([road.vehicles.index(v) for v in self._vehicles])),
            lane_change_ready=self._lane_change_ready(),
        )

    def _t(self) -> float:
        return self._k * self.dt

    def _command(self, a: np.ndarray) -> np.ndarray:
        floor = -np.array([v.speed for v in self._vehicles]) / self.dt  # m/s²: to a stop in one step
        self.floored_commands += int(np.count_nonzero(a < floor))
        return np.maximum(a, floor)

    def step(self, accel: np.ndarray | None = None) -> FollowerState:
        action = self._action(accel)
        if self._replay is not None:
            leader, speeds = self._replay
            target = speeds[min(self._k + 1, len(speeds) - 1)]
            leader.action = {"steering": 0.0, "acceleration": (target - leader.speed) / self.dt}
        self._execute_lane_changes()
        self._env.step(action)
        self._k += 1
        for v in self._vehicles + ([self._replay[0]] if self._replay else []):
            if -1e-9 < v.speed < 0.0:
                v.speed = 0.0  # the rounding of a stop over sub-steps (a stop is an exact 0 in the table)
        return self._follower_state()

    @property
    def lane_changes(self) -> int:
        """Lane changes highway-env's MOBIL started in the current episode."""
        road = getattr(self._env, "road", None)
        return sum(getattr(v, "lane_changes_started", 0) for v in getattr(road, "vehicles", ()))
