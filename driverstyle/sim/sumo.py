"""All SUMO access of driverstyle: the libsumo adapter, routes files, the binary's path.

libsumo runs one simulation per process, so at most one :class:`SumoSim` may be open at a time.
Each episode is a plain SUMO run (``car_following.sumocfg`` plus a routes file written from the
:class:`~driverstyle.scenario.EpisodeSpec`), so ``sumo`` itself can replay exactly the same inputs.

Per step the adapter reads every vehicle's lane, position and speed from one batch of
subscription results, lets MOBIL (:mod:`driverstyle.sim.mobil`) decide the background's lane
changes, and applies them with ``changeLane``; SUMO's own lane-change model is switched off. In a
scenario whose ego may change lanes (``lane_changing``), the ego's own MOBIL settings (its style's)
decide its changes the same way, and the tracked vehicles' lane-change columns are reported.
"""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
from dataclasses import replace
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from driverstyle.scenario import EpisodeSpec, MobilParams, Scenario, VehicleSpec
from driverstyle.sim.base import LANE_CHANGE_HOLD, FollowerState, Simulator, TrafficState, gaps_to_leaders
from driverstyle.idm import EMERGENCY_DECEL, idm_accel
from driverstyle.lanes import road_neighbour_features
from driverstyle.sim.mobil import mobil_decisions
from driverstyle.types import DriverstyleError, IDMParams, SimulationError

# Lane-change modes (TraCI bit sets). 0: no lane change at all, none by TraCI requests either
# (the ego and the leader); 256: no change on SUMO's own initiative, TraCI requests honoured but
# never into an immediate collision (the MOBIL-driven background).
LANE_CHANGE_MODE_NONE = 0
LANE_CHANGE_MODE_TRACI_ONLY = 0b01_00_00_00_00
# A controlled vehicle with learned lane-change decisions: SUMO's strategic changes (bits 0-1 =
# 01, to follow its route, where they do not conflict with a request), none for speed gain,
# cooperation or keeping right (the learned decisions are those), and a requested change only
# where it causes no immediate collision (bits 8-9 = 01). The gaps a request needs are judged
# before it is made, by MOBIL's safety criterion (driverstyle.lane_safety.safe_lane_requests), the
# one the experts obeyed: LC2013's own gap check (bits 8-9 = 11) asks gaps scaled by 1/lcAssertive
# and refused 97 % of the learned requests in simulate (6 of 214 executed on a free 3-lane highway).
LANE_CHANGE_MODE_LEARNED = 0b01_00_00_00_01
# Speed mode 0: none of SUMO's checks (safe speed, max accel/decel) override setSpeed, so a
# controlled vehicle's collisions are its controller's own.
SPEED_MODE_RAW = 0

_active: "SumoSim | None" = None  # libsumo keeps one simulation per process


def sumo_binary(name: str = "sumo") -> str:
    """Path of a SUMO binary (``sumo``, ``netconvert``...) from the eclipse-sumo package."""
    _ensure_sumo_home()
    import sumolib

    return sumolib.checkBinary(name)


def _ensure_sumo_home() -> None:
    # The PyPI packages need no SUMO_HOME, but SUMO then warns on every start; point it at them.
    if "SUMO_HOME" not in os.environ:
        try:
            import sumo

            os.environ["SUMO_HOME"] = sumo.SUMO_HOME
        except ImportError:  # pragma: no cover - eclipse-sumo is a dependency
            pass


#: SUMO's desired speed is min(maxSpeed, desiredMaxSpeed × speedFactor, lane limit × speedFactor)
#: (MSLane::getVehicleMaxSpeed). With this speed factor and desiredMaxSpeed = v0 / factor it is v0
#: on every lane whose limit is at least v0 / factor (0.45 m/s for v0 = 45 m/s): a driver's own
#: desired speed, whatever the road's limit (the "absolute" desired speed of
#: :mod:`driverstyle.desired_speed`, and the replays': SUMO rounds a vType's speed factor to 4
#: decimals, and 100 is exact).
LANE_FREE_SPEED_FACTOR = 100.0


def idm_vtype_attributes(p: IDMParams, desired_speed: float | None = None, *, speed_factor: float | None = None) -> str:
    """The attributes of a SUMO vType driving SUMO's IDM with ``p``: a, b, T, s0, δ, and the
    desired speed, ``speedDev="0"`` (no random draw) either way:

    - ``speed_factor`` None: v0 (``p.desired_speed`` unless ``desired_speed`` is given, m/s) on
      any lane, ``desiredMaxSpeed`` = v0 / :data:`LANE_FREE_SPEED_FACTOR` (exact, as Python
      prints the float) with that ``speedFactor``;
    - ``speed_factor`` given: SUMO's own convention, ``speedFactor`` = it (write it already
      rounded to 4 decimals, as SUMO rounds it: :meth:`driverstyle.desired_speed.DesiredSpeed.speed_factor`)
      and SUMO's default ``desiredMaxSpeed``: the driver wants the factor times each lane's limit.

    ``maxSpeed``, the vehicle's physical top speed, stays SUMO's default (55.6 m/s for a
    passenger car; SUMO brakes at emergency deceleration above it), and ``emergencyDecel`` is
    :data:`~driverstyle.idm.EMERGENCY_DECEL`. Calibration's replay and ``profiles.xml`` both
    write these, so an exported driver drives as it was fitted."""
    if speed_factor is None:
        v0 = float(p.desired_speed if desired_speed is None else desired_speed)
        speed = f'desiredMaxSpeed="{v0 / LANE_FREE_SPEED_FACTOR!r}" speedFactor="{LANE_FREE_SPEED_FACTOR:g}"'
    else:
        if desired_speed is not None:
            raise DriverstyleError("give a vType either a desired speed (m/s, on any lane) or a speed factor (relative to the lane's limit), not both")
        if not (np.isfinite(speed_factor) and speed_factor > 0):
            raise DriverstyleError(f"speed_factor={speed_factor!r} must be a positive number")
        speed = f'speedFactor="{float(speed_factor)!r}"'
    return (
        f'carFollowModel="IDM" accel="{p.accel:.6g}" decel="{p.decel:.6g}" tau="{p.tau:.6g}" '
        f'minGap="{p.min_gap:.6g}" delta="{p.delta:.6g}" {speed} speedDev="0" emergencyDecel="{EMERGENCY_DECEL:g}"'
    )


#: m kept free ahead of a replayed leader's last position: no vehicle comes near the road's end.
REPLAY_ROAD_MARGIN = 1000.0


def replay_road_length(spec: EpisodeSpec) -> float:
    """Road (m) a leader replay needs: the front vehicle's start, the leader's whole scripted
    travel (Σ v·dt, SUMO's Euler update) and :data:`REPLAY_ROAD_MARGIN`."""
    if spec.leader_speeds is None:
        raise SimulationError(f"episode seed {spec.seed} is not a leader replay: it scripts no leader speeds")
    front = max(v.position for v in spec.vehicles)
    return front + float(np.sum(spec.leader_speeds)) * spec.step_length + REPLAY_ROAD_MARGIN


def write_straight_road(folder: str | Path, *, edge: str, length: float, lanes: int, speed: float) -> Path:
    """A straight road of ``length`` m (``netconvert``): edge ``edge`` from node ``start`` to
    ``end``, ``lanes`` lanes of limit ``speed`` m/s, as ``sumo_scenarios/leader_replay`` is
    built. Returns the ``.net.xml``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"road_{length:.0f}"
    (stem.with_suffix(".nod.xml")).write_text(
        f'<nodes>\n    <node id="start" x="0.0" y="0.0" type="priority"/>\n'
        f'    <node id="end" x="{length:.1f}" y="0.0" type="priority"/>\n</nodes>\n')
    (stem.with_suffix(".edg.xml")).write_text(
        f'<edges>\n    <edge id={quoteattr(edge)} from="start" to="end" numLanes="{lanes}" speed="{speed:.2f}" priority="1"/>\n</edges>\n')
    net = stem.with_suffix(".net.xml")
    done = subprocess.run(
        [sumo_binary("netconvert"), "-n", str(stem.with_suffix(".nod.xml")), "-e", str(stem.with_suffix(".edg.xml")),
         "-o", str(net), "--no-turnarounds", "true"], capture_output=True, text=True)
    if done.returncode != 0 or not net.is_file():
        raise SimulationError(f"netconvert could not build a {length:.0f} m replay road: {done.stderr.strip()[:200]}")
    return net


def _depart_speed(v: VehicleSpec) -> float:
    """The departSpeed (m/s) the routes file gives SUMO: 4 decimals, as SUMO reads them back."""
    return float(f"{v.speed:.4f}")


def _depart_desired_speed(v: VehicleSpec) -> float:
    # SUMO refuses a departSpeed above the desired speed; a vehicle that starts faster than its v0
    # (after the routes file's rounding) departs with a desired speed that admits it, and the
    # adapter lowers it to v0 right after insertion.
    return max(v.idm.desired_speed, _depart_speed(v))


def _vtype_xml(type_id: str, v: VehicleSpec) -> str:
    return (
        f'    <vType id={quoteattr(type_id)} {idm_vtype_attributes(v.idm, _depart_desired_speed(v))} '
        f'length="{v.length:.6g}" laneChangeModel="LC2013" lcOvertakeRight="1" lcCooperative="0" lcSpeedGain="0" lcKeepRight="0"/>\n'
    )


def write_routes(spec: EpisodeSpec, scenario: Scenario, path: str | Path) -> Path:
    """Write the episode as a SUMO routes file: one vType (IDM) and one vehicle per vehicle."""
    path = Path(path)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>\n', f"<!-- episode seed {spec.seed} -->\n<routes>\n"]
    for v in spec.vehicles:
        lines.append(_vtype_xml(f"t_{v.vehicle_id}", v))
    lines.append(f'    <route id="main" edges={quoteattr(scenario.edge)}/>\n')
    for v in spec.vehicles:
        lines.append(
            f"    <vehicle id={quoteattr(v.vehicle_id)} type={quoteattr('t_' + v.vehicle_id)} "
            f'route="main" depart="0" departLane="{v.lane}" departPos="{v.position:.4f}" '
            f'departSpeed="{_depart_speed(v):.4f}" insertionChecks="none"/>\n'
        )
    lines.append("</routes>\n")
    path.write_text("".join(lines))
    return path


class SumoSim(Simulator):
    """The ``car_following``-type scenarios in SUMO through libsumo, with MOBIL background traffic.

    >>> with SumoSim(scenario) as sim:          # doctest: +SKIP
    ...     table = run_episode(sim, spec)
    """

    name = "sumo"

    def __init__(self, scenario: Scenario, *, mobil: MobilParams | None = None, extra_args: tuple[str, ...] = ()) -> None:
        """``extra_args``: further SUMO options for every episode, e.g. ``("--fcd-output", "x.xml")``."""
        global _active
        if _active is not None and not _active._closed:
            raise DriverstyleError("libsumo runs one simulation per process: close the open SumoSim first")
        self.scenario = scenario
        self.mobil = mobil or scenario.mobil
        self.dt = scenario.step_length
        self.extra_args = tuple(str(a) for a in extra_args)
        self._tmp = tempfile.TemporaryDirectory(prefix="driverstyle-sumo-")
        self._started = False
        self._closed = False
        self._roads: dict[float, Path] = {}  # lengthened replay roads built so far: length m → net
        self.lane_changes = 0  # background lane changes applied in the current episode
        self.own_lane_changes = 0  # lane changes the tracked vehicles' own MOBIL asked for
        # Executed background lane changes: (t s, vehicle, from lane, to lane, the new
        # follower's IDM acceleration right after the change, m/s²).
        self.lane_change_log: list[tuple[float, str, int, int, float]] = []
        _active = self

    # ----------------------------------------------------------------------------------------

    def _args(self, routes: Path, seed: int, duration: float, net: Path | None = None) -> list[str]:
        return [
            "-c", str(self.scenario.sumocfg),
            *(("-n", str(net)) if net is not None else ()),
            "-r", str(routes),
            "--seed", str(int(seed) % 2**31),
            "--end", f"{duration + 10 * self.dt:.3f}",
            *self.extra_args,
        ]

    def _replay_net(self, spec: EpisodeSpec) -> Path | None:
        """The network of a leader replay: the scenario's own when the stretch fits on it (its
        figures stay what they were), else the same road lengthened to the scenario's length × a
        power of 2 that holds the leader's whole travel (built once per length, kept for the
        run), so a stretch of any length replays behind its leader to its end."""
        if spec.leader_speeds is None:
            return None
        need = replay_road_length(spec)
        if need <= self.scenario.edge_length:
            return None
        length = self.scenario.edge_length * 2 ** math.ceil(math.log2(need / self.scenario.edge_length))
        net = self._roads.get(length)
        if net is None:
            net = self._roads[length] = write_straight_road(
                Path(self._tmp.name) / "roads", edge=self.scenario.edge, length=length,
                lanes=self.scenario.lanes, speed=self.scenario.speed_limit)
        return net

    def reset(self, spec: EpisodeSpec, *, tracked: tuple[str, ...] = ("ego",), controlled: bool = False) -> FollowerState:
        import libsumo

        if self._closed:
            raise DriverstyleError("this SumoSim is closed")
        if abs(spec.step_length - self.dt) > 1e-9:
            raise SimulationError(f"episode step {spec.step_length} s differs from the scenario's {self.dt} s")
        routes = write_routes(spec, self.scenario, Path(self._tmp.name) / "episode.rou.xml")
        args = self._args(routes, spec.seed, spec.duration, self._replay_net(spec))
        _ensure_sumo_home()
        if self._started:
            libsumo.load(args)
        else:
            libsumo.start([sumo_binary("sumo"), *args])
            self._started = True
        libsumo.simulationStep()  # inserts every vehicle (depart=0) at its departPos and speed
        present = set(libsumo.vehicle.getIDList())
        missing = [v.vehicle_id for v in spec.vehicles if v.vehicle_id not in present]
        if missing:
            raise SimulationError(
                f"SUMO could not insert {len(missing)} vehicle(s) of episode seed {spec.seed} "
                f"({', '.join(missing[:5])}); increase background.min_spacing"
            )
        self._t0 = libsumo.simulation.getTime()
        self._spec = spec
        self._ids = [v.vehicle_id for v in spec.vehicles]
        self._index = {vid: i for i, vid in enumerate(self._ids)}
        self._tracked = tuple(tracked)
        for vid in self._tracked:
            if vid not in self._index:
                raise SimulationError(f"tracked vehicle {vid!r} is not in the episode")
        self._tracked_idx = np.array([self._index[v] for v in self._tracked])
        self._controlled = controlled
        n = len(self._ids)
        self._length = np.array([v.length for v in spec.vehicles])
        self._idm = {
            name: np.array([getattr(v.idm, name) for v in spec.vehicles])
            for name in ("accel", "decel", "tau", "min_gap", "desired_speed", "delta")
        }
        self._mobil_ok = np.array([v.lane_changes for v in spec.vehicles]) & ~np.isin(np.arange(n), self._tracked_idx)
        # Tracked vehicles with their own MOBIL settings (the styled ego of lane_changing) decide
        # their lane changes with those, unless a controller drives them.
        own_specs = [] if controlled else [spec.vehicles[self._index[vid]] for vid in self._tracked]
        self._own_mobil = [(self._index[v.vehicle_id], v.mobil) for v in own_specs if v.lane_changes and v.mobil is not None]
        own = {self._ids[i] for i, _ in self._own_mobil}
        # Each vehicle decides every decision_interval s, at its own phase (from the episode seed).
        phase_rng = np.random.default_rng([spec.seed, 0x4D4F42])
        self._next_decision = phase_rng.uniform(0.0, self.mobil.decision_interval, n)
        variables = [libsumo.VAR_LANE_INDEX, libsumo.VAR_LANEPOSITION, libsumo.VAR_SPEED]
        for vid, v in zip(self._ids, spec.vehicles):
            libsumo.vehicle.subscribe(vid, variables)
            keeps_lane = not v.lane_changes or (vid in self._tracked and vid not in own)
            libsumo.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_NONE if keeps_lane else LANE_CHANGE_MODE_TRACI_ONLY)
            depart_v0 = _depart_desired_speed(v)
            if depart_v0 != v.idm.desired_speed:
                # desiredMaxSpeed × factor = v0 (TraCI takes the factor unrounded).
                libsumo.vehicle.setSpeedFactor(vid, LANE_FREE_SPEED_FACTOR * v.idm.desired_speed / depart_v0)
            if controlled and vid in self._tracked:
                libsumo.vehicle.setSpeedMode(vid, SPEED_MODE_RAW)
        self.lane_changes = 0
        self.own_lane_changes = 0
        self.lane_change_log = []
        self._pending: list[tuple[float, int, int, int]] = []
        self._learned_lane_changes: set[str] = set()  # tracked vehicles switched to LANE_CHANGE_MODE_LEARNED
        self._leader_speeds = spec.leader_speeds
        self._step_index = 0
        if spec.leader_speeds is not None:
            # Leader replay: the record drives the leader; nothing in SUMO may override it.
            libsumo.vehicle.setSpeedMode("leader", SPEED_MODE_RAW)
        self._present = np.ones(n, dtype=bool)
        self._read_state()
        # Distances count from where SUMO put each vehicle (routes files round departPos).
        self._start_pos = self._pos[self._tracked_idx].copy()
        return self._follower_state(np.zeros(len(self._tracked), dtype=bool))

    def _read_state(self) -> None:
        import libsumo

        results = libsumo.vehicle.getAllSubscriptionResults()
        n = len(self._ids)
        lane = np.full(n, -1, dtype=int)
        pos = np.full(n, np.nan)
        speed = np.full(n, np.nan)
        lane_key, pos_key, speed_key = libsumo.VAR_LANE_INDEX, libsumo.VAR_LANEPOSITION, libsumo.VAR_SPEED
        index = self._index
        for vid, r in results.items():
            i = index[vid]
            lane[i] = r[lane_key]
            pos[i] = r[pos_key]
            speed[i] = r[speed_key]
        self._present = lane >= 0  # vehicles that ran off the end of the road are gone
        self._lane, self._pos, self._speed = lane, pos, speed

    def traffic_state(self) -> tuple[TrafficState, np.ndarray]:
        """The vehicles still on the road, and their indices in the episode's vehicle list."""
        keep = np.flatnonzero(self._present)
        state = TrafficState(
            lane=self._lane[keep],
            position=self._pos[keep],
            speed=self._speed[keep],
            length=self._length[keep],
            **{f"idm_{k}": v[keep] for k, v in self._idm.items()},
        )
        return state, keep

    def _follower_state(self, collided: np.ndarray) -> FollowerState:
        import libsumo

        state, keep = self.traffic_state()
        where = np.searchsorted(keep, self._tracked_idx)
        on_road = self._present[self._tracked_idx]
        gap, leader_speed = gaps_to_leaders(state, np.where(on_road, where, 0))
        neighbours = None
        if self.scenario.ego_lane_changes:
            neighbours = self._neighbours(state, np.where(on_road, where, 0), on_road)
        return FollowerState(
            t=round(libsumo.simulation.getTime() - self._t0, 9),
            vehicle_ids=self._tracked,
            position=self._pos[self._tracked_idx] - self._start_pos,
            lane=self._lane[self._tracked_idx],
            speed=self._speed[self._tracked_idx],
            gap=np.where(on_road, gap, np.nan),
            leader_speed=np.where(on_road, leader_speed, np.nan),
            collided=collided,
            neighbours=neighbours,
        )

    def _neighbours(self, state: TrafficState, who: np.ndarray, on_road: np.ndarray) -> dict[str, np.ndarray]:
        """The lane-change columns of the tracked vehicles (:func:`driverstyle.lanes.neighbour_features`);
        a lane exists when its index is within the road's lanes (one straight edge)."""
        return road_neighbour_features(lane=state.lane, position=state.position, length=state.length, speed=state.speed,
                                       rows=who, lanes=self.scenario.lanes, on_road=on_road)

    def _lane_change_step(self, t: float) -> None:
        import libsumo

        due = self._mobil_ok & self._present & (self._next_decision <= t + 1e-9)
        if due.any():
            self._next_decision[due] += self.mobil.decision_interval
            state, keep = self.traffic_state()
            local = np.flatnonzero(due[keep])
            movers, lanes = mobil_decisions(state, local, self.mobil, self.scenario.lanes)
            self.lane_changes += len(movers)
            for m, ln in zip(movers, lanes):
                libsumo.vehicle.changeLane(self._ids[keep[m]], int(ln), LANE_CHANGE_HOLD)
                self._pending.append((t, keep[m], int(state.lane[m]), int(ln)))
        if self._own_mobil:
            self._own_lane_change_step(t)

    def _own_lane_change_step(self, t: float) -> None:
        """MOBIL decisions of the tracked vehicles with their own settings, against the lanes as
        the background's changes of this instant leave them."""
        import libsumo

        state = None
        for i, params in self._own_mobil:
            if not self._present[i] or self._next_decision[i] > t + 1e-9:
                continue
            self._next_decision[i] += params.decision_interval
            if state is None:
                state, keep = self.traffic_state()
                moved = [p for p in self._pending if p[0] == t]
                if moved:
                    lane = state.lane.copy()
                    where = np.searchsorted(keep, [p[1] for p in moved])
                    lane[where] = [p[3] for p in moved]
                    state = replace(state, lane=lane)
            local = int(np.searchsorted(keep, i))
            movers, lanes = mobil_decisions(state, np.array([local]), params, self.scenario.lanes)
            for m, ln in zip(movers, lanes):
                libsumo.vehicle.changeLane(self._ids[keep[m]], int(ln), LANE_CHANGE_HOLD)
                self.own_lane_changes += 1

    def request_lane_changes(self, directions: np.ndarray) -> None:
        """Learned lane-change decisions of the controlled tracked vehicles (+1 left, −1 right, 0
        none), as TraCI requests under :data:`LANE_CHANGE_MODE_LEARNED`: SUMO executes one within
        :data:`LANE_CHANGE_HOLD` s where it causes no immediate collision (the gaps it needs are
        judged before, by :func:`~driverstyle.lane_safety.safe_lane_requests`)."""
        import libsumo

        if not self._controlled:
            raise SimulationError("request_lane_changes() is for controlled episodes (reset(..., controlled=True))")
        if len(directions) != len(self._tracked):
            raise SimulationError(f"request_lane_changes() needs one direction per tracked vehicle ({len(self._tracked)})")
        lanes = self._lane[self._tracked_idx]
        for vid, d, ok, lane in zip(self._tracked, directions, self._present[self._tracked_idx], lanes):
            if not ok or not d or not 0 <= lane + d < self.scenario.lanes:
                continue
            if vid not in self._learned_lane_changes:
                libsumo.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_LEARNED)
                self._learned_lane_changes.add(vid)
            libsumo.vehicle.changeLaneRelative(vid, int(np.sign(d)), LANE_CHANGE_HOLD)

    def _audit_lane_changes(self) -> None:
        """Log each executed change with the braking its new follower needs, read from SUMO
        itself (getFollower), independently of the MOBIL code that decided it."""
        import libsumo

        still = []
        for t, i, old, new in self._pending:
            if not self._present[i]:
                continue
            if self._lane[i] != new:
                if t + LANE_CHANGE_HOLD > libsumo.simulation.getTime() - self._t0:
                    still.append((t, i, old, new))
                continue
            vid = self._ids[i]
            follower, dist = libsumo.vehicle.getFollower(vid)
            acc = 0.0
            if follower and follower in self._index:
                j = self._index[follower]
                gap = dist + self._idm["min_gap"][j]  # getFollower's distance excludes the follower's minGap
                acc = float(
                    idm_accel(self._speed[j], gap, self._speed[i], **{k: v[j] for k, v in self._idm.items()})
                )
            self.lane_change_log.append((t, vid, old, new, acc))
        self._pending = still

    def step(self, accel: np.ndarray | None = None) -> FollowerState:
        import libsumo

        t = libsumo.simulation.getTime() - self._t0
        if self._controlled:
            if accel is None or len(accel) != len(self._tracked):
                raise SimulationError(f"step() needs one acceleration per tracked vehicle ({len(self._tracked)})")
            speed = self._speed[self._tracked_idx]
            target = np.maximum(0.0, speed + np.asarray(accel, dtype=float) * self.dt)
            for vid, v, ok in zip(self._tracked, target, self._present[self._tracked_idx]):
                if ok:
                    libsumo.vehicle.setSpeed(vid, float(v))
        if self._leader_speeds is not None:
            k = min(self._step_index + 1, len(self._leader_speeds) - 1)
            libsumo.vehicle.setSpeed("leader", self._leader_speeds[k])
        self._step_index += 1
        self._lane_change_step(t)
        libsumo.simulationStep()
        # A tracked vehicle collides when it runs into another (SUMO's collider); the vehicle it
        # hits is the victim and drives on (a chain's car rear-ended by its follower).
        colliding = {c.collider for c in libsumo.simulation.getCollisions()}
        self._read_state()
        if self._pending:
            self._audit_lane_changes()
        collided = np.array([vid in colliding for vid in self._tracked], dtype=bool)
        return self._follower_state(collided)

    def close(self) -> None:
        global _active
        if self._closed:
            return
        self._closed = True
        if self._started:
            import libsumo

            try:
                libsumo.close()
            except Exception:  # noqa: BLE001 - closing twice or after a crash is not an error
                pass
        self._tmp.cleanup()
        if _active is self:
            _active = None
