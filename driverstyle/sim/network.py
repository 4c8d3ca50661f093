"""A user's SUMO scenario (any ``.sumocfg``) through libsumo, with some vehicles' car-following
handed to an outside controller: the SUMO side of ``driverstyle simulate``.

What SUMO keeps and what the controller gets
--------------------------------------------
A *controlled* vehicle's speed is set every step (``setSpeed``) from the controller's
acceleration. Its speed mode is :data:`SPEED_MODE_ENVELOPE`: SUMO's own safe speed still caps
the command, so SUMO keeps traffic lights, right of way at junctions, stops and lane changes
(its own lane-change model), while the limits on acceleration and deceleration are off (the
controller's braking is its own). SUMO's safe speed also contains the vehicle's car-following
law, which would otherwise override the controller's; so at departure each controlled vehicle is
moved to an *envelope* vType: a copy of its own type (length, width, minGap, vClass, maxSpeed,
decel, emergencyDecel) whose car-following model is Krauss with ``sigma = 0`` and ``tau`` = one
step. Krauss' safe speed only keeps a vehicle able to stop behind its leader, far behind any
learned driver's gap, so it binds at junctions, red lights, near-collisions and where SUMO's lane-change
model asks a vehicle to make room. How often it did bind is counted by ``simulate``
(``envelope_interventions``), so a policy that leans on it shows.

State is read with libsumo's per-vehicle getters, called as its C functions mapped over the
ids (no Python loop per vehicle): every lane's vehicle list in order (a vehicle's leader on its
own lane is the next on the list), then every vehicle's speed and position on its lane. SUMO's own
leader search (``getLeader``, across junctions) is asked only for the vehicles first on their
lane near its end. Events (departures, arrivals, collisions, teleports) come from one
simulation-domain subscription.

Measured on the 1000-vehicle highway of ``benchmarks/simulate.py`` (CPU time per step, a
loaded shared machine, so ratios only): per-vehicle subscriptions of speed and lane position made
SUMO's own step ≈ 35 % slower (SUMO fills every subscription's result storage inside the step)
and their conversion to Python dicts cost ≈ 1.5× the getters' read; the getters loop (read +
setSpeed) took ≈ 0.76× the subscription loop's time in all (CPU 14.2–15.2 against 18.7–19.9 ms
per step, the bare libsumo step 8.5–9.5 ms). ``vehicle.getIDList`` with a ``getLaneID`` per
vehicle reads ≈ 20 % slower than the lanes' lists. Subscribing ``VAR_LEADER`` for all vehicles
made SUMO's step 3x slower; the speed mode and the envelope vType leave it as it is.
"""

from __future__ import annotations

import os
import re
from collections import deque
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from itertools import chain, repeat
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from driverstyle.sim.base import LANE_CHANGE_HOLD
from driverstyle.sim.sumo import LANE_CHANGE_MODE_LEARNED, _ensure_sumo_home, sumo_binary
from driverstyle.types import DriverstyleError, ScenarioError, SimulationError

#: Speed mode of a controlled vehicle (TraCI bits): 1 regard the safe speed (junctions, red
#: lights, stops, the envelope vType's Krauss bound), 8 regard right of way at intersections,
#: 16 brake hard rather than pass a red light; bits 2 and 4 (max accel / decel) off.
SPEED_MODE_ENVELOPE = 0b11001
#: Speed mode without any of SUMO's checks: the controller's speeds as they are, so collisions
#: are its own (and traffic lights and right of way are not kept: for roads without junctions).
SPEED_MODE_RAW = 0
ENVELOPE_BASE_TYPE = "driverstyle_envelope"
ENVELOPE_SUFFIX = "@driverstyle"
#: vTypes SUMO defines without a routes file.
SUMO_DEFAULT_TYPES = frozenset({"DEFAULT_VEHTYPE", "DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE", "DEFAULT_CONTAINERTYPE", "DEFAULT_TAXITYPE", "DEFAULT_RAILTYPE"})
SUMO_DEFAULT_STEP = 1.0  # s, SUMO's step-length when the config gives none
#: s, the time gap SUMO's lane-change model keeps for a learned vehicle (front and rear): its
#: safety check uses the envelope's Krauss with tau = one step, which alone would cut in at a
#: tenth of a second; lcAssertive = step / this headway scales the gaps it asks back up.
LANE_CHANGE_HEADWAY = 1.0
LEADER_LOOKAHEAD = 200.0  # m, leader search distance of the subscriptions (the table's GAP_RANGE)
#: m, how far before its lane's end a learned vehicle's urgent strategic lane change takes the
#: gaps SUMO's cooperation opens (:meth:`NetworkSim.assert_urgent_changes`).
URGENT_LOOKAHEAD = 150.0
# LC2013's lane-change state bits (TraCI's LCA_* constants): a change the route needs, made
# urgent by the distance left, and blocked by a neighbour (leader or follower, either side).
_LCA_STRATEGIC, _LCA_URGENT, _LCA_BLOCKED = 8, 256, 512 | 1024 | 2048 | 4096
_EMERGENCY_BRAKING = re.compile(r"performs emergency braking")


@dataclass(frozen=True)
class SumoConfig:
    """The parts of a ``.sumocfg`` that driverstyle needs; paths resolved against its folder."""

    path: Path
    step_length: float  # s
    begin: float  # s
    end: float | None  # s, None: until the last vehicle arrives
    net_file: Path
    route_files: tuple[Path, ...]
    additional_files: tuple[Path, ...]
    outputs: dict[str, str] = field(default_factory=dict)  # <output> option → file name the config asks for


def _values(option: ET.Element | None) -> str | None:
    return None if option is None else option.get("value")


def parse_sumocfg(path: str | os.PathLike) -> SumoConfig:
    """Read a SUMO configuration file; raises :class:`ScenarioError` naming what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: no such SUMO configuration file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ScenarioError(f"{path}: not a readable SUMO configuration (XML error: {exc})") from None
    if root.tag not in ("configuration", "sumoConfiguration"):
        raise ScenarioError(f"{path}: not a SUMO configuration (root element <{root.tag}>, expected <configuration>)")
    options = {child.tag: child for section in root for child in section}
    folder = path.parent

    def files(option: str) -> tuple[Path, ...]:
        value = _values(options.get(option)) or ""
        found = []
        for name in (v.strip() for v in value.split(",")):
            if not name:
                continue
            f = Path(name) if Path(name).is_absolute() else folder / name
            if not f.is_file():
                raise ScenarioError(f"{path}: {option} {name!r} does not exist (looked in {f.parent})")
            found.append(f)
        return tuple(found)

    def number(option: str, default: float | None) -> float | None:
        value = _values(options.get(option))
        if value is None:
            return default
        try:
            x = float(value)
        except ValueError:
            raise ScenarioError(f"{path}: {option} {value!r} is not a number of seconds") from None
        if not np.isfinite(x):
            raise ScenarioError(f"{path}: {option} {value!r} is not a number of seconds")
        return x

    nets = files("net-file")
    if len(nets) != 1:
        raise ScenarioError(f"{path}: needs exactly one net-file, got {len(nets)}")
    routes = files("route-files")
    additional = files("additional-files")
    step = number("step-length", SUMO_DEFAULT_STEP)
    if step <= 0:
        raise ScenarioError(f"{path}: step-length {step} must be > 0")
    end = number("end", None)
    end = None if end is not None and end < 0 else end
    outputs = {}
    output_section = root.find("output")
    if output_section is not None:
        for child in output_section:
            value = child.get("value", "")
            # Sub-options (tripinfo-output.write-unfinished) and switches are not files.
            if "." not in child.tag and value and value.lower() not in ("true", "false"):
                outputs[child.tag] = value
    return SumoConfig(path=path, step_length=step, begin=number("begin", 0.0), end=end, net_file=nets[0],
                      route_files=routes, additional_files=additional, outputs=outputs)


def config_vtypes(config: SumoConfig) -> tuple[set[str], set[str]]:
    """The vType ids the config's route and additional files define (plus SUMO's default
    types), and their vTypeDistribution ids; streamed, so large routes files cost no memory."""
    types, distributions = set(SUMO_DEFAULT_TYPES), set()
    for f in (*config.route_files, *config.additional_files):
        try:
            for _, element in ET.iterparse(f, events=("end",)):
                if element.tag == "vType" and element.get("id"):
                    types.add(element.get("id"))
                elif element.tag == "vTypeDistribution" and element.get("id"):
                    distributions.add(element.get("id"))
                if element.tag in ("vehicle", "flow", "trip", "route"):
                    element.clear()
        except ET.ParseError as exc:
            raise ScenarioError(f"{f}: not a readable SUMO input (XML error: {exc})") from None
    return types, distributions


@dataclass(frozen=True)
class StepState:
    """What one step's batch read gives about a set of vehicles, in their order (SI units)."""

    speed: np.ndarray  # m/s
    lane: np.ndarray  # int, 0 = rightmost
    distance: np.ndarray  # m driven since departure (SUMO's odometer)
    allowed_speed: np.ndarray  # m/s, the lane's limit for the vehicle (without speed factor)
    gap: np.ndarray  # m bumper to bumper to the leader; NaN without one within LEADER_LOOKAHEAD
    leader_speed: np.ndarray  # m/s, NaN without a leader
    present: np.ndarray  # bool: on the road this step (not teleporting)
    #: m/s, the speed SUMO's own models wanted for this step (``getSpeedWithoutTraCI``: the
    #: envelope's car-following, stops, and the lane-change model's speed wishes, its own and
    #: those other vehicles asked of it) for controlled vehicles; NaN for the others.
    sumo_speed: np.ndarray | None = None
    #: int, each vehicle's row in this step's read (−1: absent): what :meth:`NetworkSim.neighbours` takes.
    row: np.ndarray | None = None
    #: int, each vehicle's edge (an index into the network's edges; −1 absent): a lane index that
    #: changes while the edge stays is a lane change.
    edge: np.ndarray | None = None


class NetworkSim:
    """One libsumo run of a user's config. Events (departures, arrivals) come from a simulation
    subscription; vehicle state from vehicle subscriptions, all read in one call per step.

    >>> sim = NetworkSim(config, outdir, seed=0)          # doctest: +SKIP
    >>> while sim.running(): departed = sim.step()
    """

    _active: "NetworkSim | None" = None

    def __init__(self, config: SumoConfig, workdir: Path, *, seed: int, end: float | None = None, sumo_safety: bool = True,
                 extra_args: tuple[str, ...] = ()) -> None:
        import libsumo

        if NetworkSim._active is not None:
            raise DriverstyleError("libsumo runs one simulation per process: close the open NetworkSim first")
        self.config = config
        self.dt = config.step_length
        self.end = end if end is not None else config.end
        self.workdir = Path(workdir)
        self.log_path = self.workdir / "sumo-messages.log"
        envelope = self.workdir / "driverstyle-envelope.add.xml"
        # tau of one step: SUMO warns below that, and the bound stays loose.
        envelope.write_text(
            '<additional>\n'
            f'    <vType id={quoteattr(ENVELOPE_BASE_TYPE)} carFollowModel="Krauss" sigma="0" tau="{self.dt:.6g}" speedDev="0"/>\n'
            '</additional>\n'
        )
        args = ["-c", str(config.path), "--seed", str(int(seed) % 2**31),
                "--additional-files", ",".join(str(f) for f in (*config.additional_files, envelope)),
                "--error-log", str(self.log_path), "--no-warnings", "false", "--no-step-log", "true",
                "--duration-log.disable", "true"]
        for option, value in config.outputs.items():
            args += [f"--{option}", str(self.workdir / Path(value).name)]
        if self.end is not None:
            args += ["--end", f"{self.end:.6g}"]
        args += [str(a) for a in extra_args]
        _ensure_sumo_home()
        try:
            libsumo.start([sumo_binary("sumo"), *args])
        except Exception as exc:  # libsumo raises its own kinds for every SUMO error
            raise SimulationError(f"{config.path}: SUMO refused the configuration ({_one_line(exc)})") from None
        NetworkSim._active = self
        self._lib = libsumo
        # libsumo's C functions themselves, without the Python wrappers' overhead (a third of a
        # getter's cost): called for every vehicle every step.
        c = libsumo._libsumo
        self._get_speed, self._get_lane_position = c.vehicle_getSpeed, c.vehicle_getLanePosition
        self._get_distance, self._get_leader, self._set_speed = c.vehicle_getDistance, c.vehicle_getLeader, c.vehicle_setSpeed
        self._get_own_speed = c.vehicle_getSpeedWithoutTraCI
        self._lane_vehicles = c.lane_getLastStepVehicleIDs
        # Every lane's length, limit and index, queried once: a vehicle's lane and order come
        # from the lanes' vehicle lists of each step.
        self._lane_ids = lane_ids = libsumo.lane.getIDList()
        self._lane_codes = np.arange(len(lane_ids), dtype=np.int64)
        self._lane_length = np.array([libsumo.lane.getLength(x) for x in lane_ids], dtype=float)
        self._lane_speed = np.array([libsumo.lane.getMaxSpeed(x) for x in lane_ids], dtype=float)
        self._lane_index = np.array([int(x.rsplit("_", 1)[1]) if x.rsplit("_", 1)[-1].isdigit() else 0 for x in lane_ids], dtype=np.int64)
        edges = [x.rsplit("_", 1)[0] for x in lane_ids]
        _, self._lane_edge = np.unique(edges, return_inverse=True)
        self._lane_edge = self._lane_edge.astype(np.int64)
        self._internal = np.array([x.startswith(":") for x in lane_ids], dtype=bool)  # inside a junction
        self._beside: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # per vClass: each lane's left and right lane (−1: none)
        # A vehicle's lane-sorted key for the neighbour search: lane code × span + position.
        self._key_span = float(self._lane_length.max() + 1.0) if len(lane_ids) else 1.0
        # Events (departures, arrivals, collisions, teleports) and the clock: one subscription
        # of the simulation domain, read once per step.
        libsumo.simulation.subscribe([libsumo.VAR_DEPARTED_VEHICLES_IDS, libsumo.VAR_ARRIVED_VEHICLES_IDS,
                                      libsumo.VAR_COLLIDING_VEHICLES_NUMBER, libsumo.VAR_TELEPORT_STARTING_VEHICLES_NUMBER,
                                      libsumo.VAR_MIN_EXPECTED_VEHICLES, libsumo.VAR_TIME])
        self._sim_results = libsumo.simulation.getSubscriptionResults()
        self._type_values: dict[tuple[str, str], float] = {}
        self._length: dict[str, float] = {}  # m, per vehicle on the network
        self._odometer: set[str] = set()  # vehicles whose distance driven is read
        self._controlled: set[str] = set()  # vehicles handed to the controller (take_control)
        self._assertive: set[str] = set()  # controlled vehicles at lcAssertive 1 (assert_urgent_changes)
        self._lc_assertive = f"{self.dt / LANE_CHANGE_HEADWAY:.6g}"  # a controlled vehicle's lcAssertive (take_control)
        self._flat: list[str] = []
        self._row_of: dict[str, int] = {}
        self._speed_all = self._pos_all = self._length_all = np.zeros(0)
        self._code_all = self._leader_all = np.zeros(0, dtype=np.int64)

        self._envelope_of_type: dict[str, str] = {}
        self.speed_mode = SPEED_MODE_ENVELOPE if sumo_safety else SPEED_MODE_RAW
        self.inserted = self.arrived = self.colliding_vehicles = self.teleports = 0
        self._collided_pairs: set[tuple[str, str]] = set()  # (collider, victim): one collision, however long it lasts
        self.vehicle_updates = 0  # Σ over steps of vehicles on the network
        self.running_max = 0
        self._running = 0
        self._closed = False

    # ------------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        return float(self._sim_results[self._lib.VAR_TIME])

    def running(self) -> bool:
        """Whether another step is due: before the end time, and vehicles still expected."""
        if self.end is not None and self.time >= self.end - 1e-9:
            return False
        return self.time < self.config.begin + self.dt or self._sim_results[self._lib.VAR_MIN_EXPECTED_VEHICLES] > 0

    def vehicle_type(self, vid: str) -> str:
        """A departed vehicle's vType (one query per departure, not per step)."""
        return self._lib.vehicle.getTypeID(vid)

    def type_value(self, type_id: str, name: str) -> float:
        """A vType's ``name`` (``MinGap`` m, ``Decel`` m/s², ``Length`` m...), queried once per
        type and name."""
        key = (type_id, name)
        if key not in self._type_values:
            self._type_values[key] = float(getattr(self._lib.vehicletype, f"get{name}")(type_id))
        return self._type_values[key]

    def subscribe(self, vid: str, type_id: str, *, odometer: bool) -> None:
        """Register a departed vehicle: its length (for its followers' gaps) and, with
        ``odometer``, that its distance driven is read each step (recorded vehicles only).
        Nothing is subscribed in SUMO: the reads are per-vehicle getters (module docstring)."""
        self._length[vid] = self.type_value(type_id, "Length")
        if odometer:
            self._odometer.add(vid)

    def vehicle_class(self, type_id: str) -> str:
        """A vType's vClass (``passenger``, ``truck``...), queried once per type."""
        key = (type_id, "VehicleClass")
        if key not in self._type_values:
            self._type_values[key] = self._lib.vehicletype.getVehicleClass(type_id)
        return self._type_values[key]

    def take_control(self, vid: str, type_id: str, *, learned_lane_changes: bool = False) -> None:
        """Hand a departed vehicle's car-following to the controller (see the module docstring);
        with ``learned_lane_changes`` its discretionary lane changes too (:meth:`request_lane_changes`)."""
        lib = self._lib
        envelope = self._envelope_of_type.get(type_id)
        if envelope is None:
            envelope = type_id + ENVELOPE_SUFFIX
            vt = lib.vehicletype
            vt.copy(ENVELOPE_BASE_TYPE, envelope)
            for name in ("Length", "Width", "MinGap", "MaxSpeed", "Decel", "EmergencyDecel", "Accel", "Height"):
                getattr(vt, f"set{name}")(envelope, getattr(vt, f"get{name}")(type_id))
            vt.setVehicleClass(envelope, vt.getVehicleClass(type_id))
            self._envelope_of_type[type_id] = envelope
        lib.vehicle.setType(vid, envelope)  # keeps the vehicle's own speed factor
        self._controlled.add(vid)
        lib.vehicle.setSpeedMode(vid, self.speed_mode)
        # A vType copy does not carry lane-change parameters: set on the vehicle.
        lib.vehicle.setParameter(vid, "laneChangeModel.lcAssertive", self._lc_assertive)
        if learned_lane_changes:
            lib.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_LEARNED)

    def request_lane_changes(self, ids: list[str], directions: np.ndarray) -> None:
        """Ask SUMO for the lane changes ``directions`` (+1 left, −1 right, 0 none; one per id) of
        vehicles under :meth:`take_control` with ``learned_lane_changes``: each is executed
        within :data:`~driverstyle.sim.base.LANE_CHANGE_HOLD` s where it causes no immediate
        collision (the gaps it needs are the caller's to judge first:
        :func:`~driverstyle.lane_safety.safe_lane_requests`)."""
        change = self._lib.vehicle.changeLaneRelative
        for i in np.flatnonzero(directions).tolist():
            change(ids[i], int(np.sign(directions[i])), LANE_CHANGE_HOLD)

    @property
    def collisions(self) -> int:
        """Collisions so far: distinct (collider, victim) pairs SUMO reported."""
        return len(self._collided_pairs)

    def speed_factor(self, vid: str) -> float:
        """A departed vehicle's own speed factor (one query per departure)."""
        return float(self._lib.vehicle.getSpeedFactor(vid))

    def step(self) -> tuple[list[str], set[str]]:
        """Advance one step; returns the vehicles that departed in it (in SUMO's order) and
        those that arrived."""
        lib = self._lib
        lib.simulationStep()
        r = self._sim_results = lib.simulation.getSubscriptionResults()
        departed = list(r[lib.VAR_DEPARTED_VEHICLES_IDS])
        arrived = r[lib.VAR_ARRIVED_VEHICLES_IDS]
        self.inserted += len(departed)
        self.arrived += len(arrived)
        if r[lib.VAR_COLLIDING_VEHICLES_NUMBER]:
            self.colliding_vehicles += int(r[lib.VAR_COLLIDING_VEHICLES_NUMBER])  # vehicle-steps in a collision
            self._collided_pairs.update((c.collider, c.victim) for c in lib.simulation.getCollisions())  # rare: one query then
        self.teleports += int(r[lib.VAR_TELEPORT_STARTING_VEHICLES_NUMBER])
        self._running += len(departed) - len(arrived)
        for vid in arrived:
            self._length.pop(vid, None)
            self._odometer.discard(vid)
            self._controlled.discard(vid)
            self._assertive.discard(vid)
        self.running_max = max(self.running_max, self._running)
        self.vehicle_updates += self._running
        return departed, set(arrived)

    def read(self) -> None:
        """The one read of every vehicle on the network for this step (after :meth:`step`):
        each lane's vehicles in order, then every vehicle's speed and position on its lane,
        by libsumo's C getters mapped over the ids (``map`` from C, no Python loop per vehicle:
        it runs every step for every vehicle)."""
        lists = list(map(self._lane_vehicles, self._lane_ids))
        counts = np.fromiter(map(len, lists), np.int64, len(lists))
        self._flat = flat = list(chain.from_iterable(lists))
        n = len(flat)
        self._row_of = dict(zip(flat, range(n)))
        self._code_all = np.repeat(self._lane_codes, counts)
        # Each lane's vehicles, upstream first: a vehicle's leader on its lane is the next one,
        # and a lane's first vehicle (its downstream end) has none on it.
        self._leader_all = np.arange(1, n + 1)
        self._leader_all[np.cumsum(counts)[counts > 0] - 1] = -1
        self._speed_all = np.fromiter(map(self._get_speed, flat), float, n)
        self._pos_all = np.fromiter(map(self._get_lane_position, flat), float, n)
        self._length_all = np.fromiter(map(self._length.get, flat, repeat(0.0)), float, n)

    def state(self, ids: list[str], min_gap: np.ndarray, *, odometer: bool = True) -> StepState:
        """The state of tracked vehicles ``ids`` from this step's :meth:`read`. A vehicle's
        leader is the next one on its lane; a vehicle first on its lane within
        :data:`LEADER_LOOKAHEAD` of the lane's end asks SUMO's own leader search (across
        junctions, ``getLeader``: a few vehicles per step). ``min_gap`` (m) per vehicle is added
        to SUMO's leader distance, which excludes it. ``odometer``: read the distance driven of
        the vehicles registered with it."""
        n = len(ids)
        rows = np.fromiter(map(self._row_of.get, ids, repeat(-1)), np.int64, n)
        if not len(self._speed_all):  # nobody on a lane: all teleporting
            rows[:] = -1
            self._speed_all = self._pos_all = self._length_all = np.zeros(1)
            self._code_all = self._leader_all = np.full(1, -1, dtype=np.int64)
        present = rows >= 0
        r = np.where(present, rows, 0)
        c = np.where(present, self._code_all[r], 0)
        lane_length = self._lane_length[c] if len(self._lane_length) else np.zeros(n)
        speed = np.where(present, self._speed_all[r], np.nan)
        pos = self._pos_all[r]
        lead = np.where(present, self._leader_all[r], -1)
        has = lead >= 0
        ll = np.maximum(lead, 0)
        gap = np.where(has, self._pos_all[ll] - self._length_all[ll] - pos, np.nan)
        leader_speed = np.where(has, self._speed_all[ll], np.nan)
        # Leaders beyond the lane's end, from SUMO's own search.
        needing = np.flatnonzero(present & ~has & (lane_length - pos < LEADER_LOOKAHEAD)).tolist()
        if needing:
            row_of, get_leader = self._row_of, self._get_leader
            for i, (leader_id, dist) in zip(needing, map(get_leader, [ids[i] for i in needing], repeat(LEADER_LOOKAHEAD))):
                j = row_of.get(leader_id, -1) if leader_id else -1
                if j >= 0 and dist >= 0:
                    gap[i] = dist + min_gap[i]
                    leader_speed[i] = self._speed_all[j]
        with np.errstate(invalid="ignore"):
            none = ~(gap <= LEADER_LOOKAHEAD)
        gap[none] = np.nan
        leader_speed[none] = np.nan
        # What SUMO's own models wanted for the controlled vehicles this step: its lane-change
        # model's speed wishes (make room for a merging car, slow down to reach a needed lane)
        # are in it, and a setSpeed overrides them (the controller decides what to honour).
        own = np.full(n, np.nan)
        controlled = np.flatnonzero(np.fromiter(map(self._controlled.__contains__, ids), bool, n) & present)
        if len(controlled):
            own[controlled] = np.fromiter(map(self._get_own_speed, [ids[i] for i in controlled.tolist()]), float, len(controlled))
        distance = np.full(n, np.nan)
        if odometer and self._odometer:
            recorded = np.fromiter(map(self._odometer.__contains__, ids), bool, n) & present
            which = np.flatnonzero(recorded)
            distance[which] = np.fromiter(map(self._get_distance, [ids[i] for i in which.tolist()]), float, len(which))
        return StepState(speed=speed, lane=np.where(present, self._lane_index[c], -1), distance=distance,
                         allowed_speed=np.where(present, self._lane_speed[c], np.nan),
                         gap=gap, leader_speed=leader_speed, present=present, sumo_speed=own,
                         row=np.where(present, rows, -1), edge=np.where(present, self._lane_edge[c], -1))

    def _lanes_beside(self, vclass: str) -> tuple[np.ndarray, np.ndarray]:
        """Each lane's left and right neighbour on its edge that ``vclass`` may use (lane codes,
        −1: none; none inside junctions, where SUMO changes no lanes), computed once per vClass."""
        if vclass not in self._beside:
            lane = self._lib.lane
            code_of = dict(zip(self._lane_ids, self._lane_codes.tolist()))
            def usable(lane_id: str) -> bool:
                allowed = lane.getAllowed(lane_id)  # empty: every class not disallowed
                return vclass in allowed if allowed else vclass not in lane.getDisallowed(lane_id)
            sides = []
            for step in (1, -1):
                beside = np.full(len(self._lane_ids), -1, dtype=np.int64)
                for c, lane_id in enumerate(self._lane_ids):
                    if self._internal[c]:
                        continue
                    edge, index = lane_id.rsplit("_", 1)
                    other = f"{edge}_{int(index) + step}" if index.isdigit() else None
                    if other in code_of and usable(other):
                        beside[c] = code_of[other]
                sides.append(beside)
            self._beside[vclass] = (sides[0], sides[1])
        return self._beside[vclass]

    def neighbours(self, ids: list[str], rows: np.ndarray, vclass: str = "passenger") -> dict[str, np.ndarray]:
        """The lane-change columns (:data:`~driverstyle.types.LANE_CHANGE_COLUMNS`' lane-exists
        and neighbour columns, with :mod:`driverstyle.lanes`' conventions: gaps bumper to bumper
        in m, relative speeds in m/s, NaN where absent or beyond GAP_RANGE) of the vehicles
        ``ids`` at this step's read ``rows`` (:attr:`StepState.row`; −1 absent). A lane exists
        where the edge has one beside the vehicle's that ``vclass`` may use. Neighbours on the
        same edge come from the lanes' sorted lists; beyond the edge's ends (a vehicle near the
        end without a leader there, or near the start without a follower) from SUMO's own
        search (``getNeighbors``), for those few vehicles only."""
        from driverstyle.types import GAP_RANGE, LANE_SIDES, lane_exists_column, neighbour_gap_column, neighbour_speed_column

        n = len(rows)
        out: dict[str, np.ndarray] = {}
        if not len(self._code_all):  # nobody on a lane this step
            for side in LANE_SIDES:
                out[lane_exists_column(side)] = np.zeros(n, dtype=bool)
                for role in ("leader", "follower"):
                    out[neighbour_gap_column(side, role)] = np.full(n, np.nan)
                    out[neighbour_speed_column(side, role)] = np.full(n, np.nan)
            return out
        present = rows >= 0
        r = np.where(present, rows, 0)
        code = np.where(present, self._code_all[r], -1)
        pos, speed, length = self._pos_all[r], self._speed_all[r], self._length_all[r]
        lane_length = self._lane_length[np.maximum(code, 0)]
        key = self._code_all * self._key_span + self._pos_all  # ascending: lanes in order, each upstream first
        last = len(key) - 1
        for side, side_code in zip(LANE_SIDES, self._lanes_beside(vclass)):
            other = np.where(code >= 0, side_code[np.maximum(code, 0)], -1)
            exists = other >= 0
            out[lane_exists_column(side)] = exists
            ahead = np.searchsorted(key, other * self._key_span + pos, side="left")  # the first at or ahead
            found = {"leader": exists & (ahead <= last) & (self._code_all[np.minimum(ahead, last)] == other),
                     "follower": exists & (ahead >= 1) & (self._code_all[np.maximum(ahead - 1, 0)] == other)}
            j = {"leader": np.where(found["leader"], ahead, 0), "follower": np.where(found["follower"], ahead - 1, 0)}
            gaps = {"leader": np.where(found["leader"], self._pos_all[j["leader"]] - self._length_all[j["leader"]] - pos, np.nan),
                    "follower": np.where(found["follower"], pos - length - self._pos_all[j["follower"]], np.nan)}
            rel = {role: np.where(found[role], self._speed_all[j[role]] - speed, np.nan) for role in found}
            # Beyond the edge's ends, SUMO's own search (mode bit 0: right, bit 1: leaders), for
            # the few vehicles near an end without that neighbour on the edge.
            beyond = {"leader": exists & ~found["leader"] & (lane_length - pos < GAP_RANGE),
                      "follower": exists & ~found["follower"] & (pos - length < GAP_RANGE)}
            for role, mode in (("leader", 2), ("follower", 0)):
                for i in np.flatnonzero(beyond[role]).tolist():
                    hits = self._lib.vehicle.getNeighbors(ids[i], mode | (1 if side == "right" else 0))
                    k = self._row_of.get(hits[0][0], -1) if hits else -1
                    if k >= 0:
                        # SUMO's distance leaves out the minGap of the one behind (as getLeader's does).
                        gaps[role][i] = hits[0][1] + self._min_gap(ids[i] if role == "leader" else hits[0][0])
                        rel[role][i] = self._speed_all[k] - speed[i]
            for role in ("leader", "follower"):
                with np.errstate(invalid="ignore"):
                    far = ~(gaps[role] <= GAP_RANGE)
                gaps[role][far] = np.nan
                rel[role][far] = np.nan
                out[neighbour_gap_column(side, role)] = gaps[role]
                out[neighbour_speed_column(side, role)] = rel[role]
        return out

    def assert_urgent_changes(self, ids: list[str], rows: np.ndarray) -> int:
        """Learned vehicles ``ids`` (at read rows ``rows``; −1: not on a lane) that must change
        lanes soon take the gaps SUMO's cooperation opens: within :data:`URGENT_LOOKAHEAD` of its
        lane's end, a vehicle whose route needs the lane beside it (LC2013's state after the last
        step: strategic, urgent, blocked) changes at SUMO's own assertiveness (lcAssertive 1),
        and at one step / :data:`LANE_CHANGE_HEADWAY` again once it is not. Returns how many
        vehicles are at lcAssertive 1 now.

        Why: LC2013 asks the neighbours of such a vehicle to make room (the follower falls back,
        the changer drops behind its leader) only as far as the envelope's one-step secure gap,
        while the gaps it demands of a learned changer are scaled up to a 1-s headway
        (:meth:`take_control`). The two never meet: on the city grid a learned follower stayed a
        metre behind a changer for 20 s, both stopped abreast before the light, and SUMO
        teleported the changer ("waited too long (wrong lane)"). Making the follower drop back
        further instead blocked junctions ("waited too long (yield)") where the pair stood at the
        stop line. A driver whose turn is close accepts the short gap a yielding driver opens."""
        on = rows >= 0
        near = np.zeros(len(ids), dtype=bool)
        if on.any():  # (nobody on a lane: all teleporting)
            r = np.where(on, rows, 0)
            code = self._code_all[r]
            near = on & ~self._internal[code] & (self._lane_length[code] - self._pos_all[r] < URGENT_LOOKAHEAD)
        state, set_parameter = self._lib.vehicle.getLaneChangeState, self._lib.vehicle.setParameter
        urgent = set()
        for i in np.flatnonzero(near).tolist():
            vid = ids[i]
            for direction in (+1, -1):
                bits = state(vid, direction)[0]
                if bits & _LCA_STRATEGIC and bits & _LCA_URGENT and bits & _LCA_BLOCKED:
                    urgent.add(vid)
                    break
        for vid in urgent - self._assertive:
            set_parameter(vid, "laneChangeModel.lcAssertive", "1")
        for vid in self._assertive - urgent:
            if vid in self._controlled:
                set_parameter(vid, "laneChangeModel.lcAssertive", self._lc_assertive)
        self._assertive = urgent
        return len(urgent)

    def _min_gap(self, vid: str) -> float:
        return self.type_value(self._lib.vehicle.getTypeID(vid), "MinGap")

    def command(self, ids: list[str], speed: np.ndarray) -> None:
        """Set the controlled vehicles' speeds for the next step (m/s)."""
        deque(map(self._set_speed, ids, speed.tolist()), maxlen=0)  # called from C, without a Python loop

    def emergency_braking_warnings(self) -> int:
        """SUMO's "performs emergency braking" warnings so far (from its message log)."""
        if not self.log_path.is_file():
            return 0
        with open(self.log_path, encoding="utf-8", errors="replace") as f:
            return sum(1 for line in f if _EMERGENCY_BRAKING.search(line))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._lib.close()
        except Exception:  # noqa: BLE001 - closing after a crash is not an error
            pass
        NetworkSim._active = None

    def __enter__(self) -> "NetworkSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def bare_sumo_run(config: SumoConfig, workdir: Path, *, seed: int, end: float | None = None, extra_args: tuple[str, ...] = ()) -> dict:
    """Run the ``sumo`` binary itself on ``config`` (its own car-following for every vehicle):
    the reference of the throughput benchmark. Returns its vehicle updates per second (SUMO's
    own "UPS" statistic), wall seconds of its simulation loop, and its warnings."""
    import subprocess

    log = Path(workdir) / "bare-sumo-messages.log"
    args = [sumo_binary("sumo"), "-c", str(config.path), "--seed", str(int(seed) % 2**31), "--error-log", str(log),
            "--no-warnings", "false", "--no-step-log", "true", "--duration-log.statistics", "true",
            *(a for option, value in config.outputs.items() for a in (f"--{option}", str(Path(workdir) / ("bare-" + Path(value).name))))]
    if end is not None:
        args += ["--end", f"{end:.6g}"]
    args += [str(a) for a in extra_args]
    _ensure_sumo_home()
    done = subprocess.run(args, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SimulationError(f"{config.path}: sumo failed ({done.stderr.strip().splitlines()[-1] if done.stderr.strip() else done.returncode})")
    text = done.stdout + done.stderr
    ups = re.search(r"UPS:\s*([0-9.]+)", text)
    duration = re.search(r"Duration:\s*([0-9.]+)\s*s", text)
    collisions = re.search(r"Collisions:\s*(\d+)", text)
    teleports = re.search(r"Teleports:\s*(\d+)", text)
    emergency = sum(1 for line in log.read_text(errors="replace").splitlines() if _EMERGENCY_BRAKING.search(line)) if log.is_file() else 0
    return {
        "ups": float(ups.group(1)) if ups else float("nan"),
        "seconds": float(duration.group(1)) if duration else float("nan"),
        "collisions": int(collisions.group(1)) if collisions else 0,
        "teleports": int(teleports.group(1)) if teleports else 0,
        "emergency_braking_warnings": emergency,
    }


# --------------------------------------------------------------------------------------------
# Scenarios built from SUMO's own tools (demos, benchmarks, tests)
# --------------------------------------------------------------------------------------------

#: SUMO's IDM for the built scenarios' cars (the all-IDM reference): a, b, T, s0 as SUMO's
#: defaults for passenger cars, no speed spread so both sides of a comparison meet the same demand.
_CAR_VTYPE = ('<vType id="car" carFollowModel="IDM" accel="2.6" decel="4.5" emergencyDecel="9" tau="1.0" minGap="2.5" '
              'length="5" delta="4" speedFactor="{factor}" speedDev="{dev}"/>')


def _sumocfg(path: Path, *, net: str, routes: str, step_length: float, end: float | None, outputs: dict[str, str], extra: str = "") -> Path:
    out = "".join(f'        <{k} value={quoteattr(v)}/>\n' for k, v in outputs.items())
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<configuration>\n'
        f'    <input>\n        <net-file value="{net}"/>\n        <route-files value="{routes}"/>\n    </input>\n'
        f'    <time>\n        <step-length value="{step_length:g}"/>\n'
        + (f'        <end value="{end:g}"/>\n' if end is not None else "")
        + '    </time>\n'
        '    <processing>\n        <collision.action value="warn"/>\n        <time-to-teleport value="300"/>\n' + extra + '    </processing>\n'
        + (f'    <output>\n{out}    </output>\n' if out else "")
        + '    <report>\n        <no-step-log value="true"/>\n    </report>\n</configuration>\n'
    )
    return path


def run_tool(args: list[str], what: str) -> None:
    """Run one of SUMO's programs (``args``); a failure raises SimulationError naming ``what``
    and the program's last line of output."""
    import subprocess

    done = subprocess.run(args, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or [f"exit status {done.returncode}"]
        raise SimulationError(f"{what} failed: {tail[0][:200]}")


def build_city_grid(folder: str | os.PathLike, *, blocks: int = 3, block_length: float = 200.0, lanes: int = 1,
                    speed: float = 13.89, trips_until: float = 300.0, period: float = 2.0, seed: int = 0,
                    step_length: float = 0.1, outputs: dict[str, str] | None = None) -> Path:
    """A city grid with traffic lights at every inner junction (SUMO's ``netgenerate``) and random
    car trips (``randomTrips.py``, one every ``period`` s until ``trips_until``), all of vType
    ``car`` (SUMO's IDM; duarouter copies the vType into the routes file). Returns the
    ``.sumocfg``; it runs until the last trip arrives."""
    import sys

    import sumo

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    run_tool([sumo_binary("netgenerate"), "--grid", "--grid.number", str(blocks + 1), "--grid.length", f"{block_length:g}",
               "--default.lanenumber", str(lanes), "--default.speed", f"{speed:g}", "--tls.guess", "true",
               "--no-turnarounds", "true", "--seed", str(seed), "-o", str(folder / "grid.net.xml")], "netgenerate")
    (folder / "car.add.xml").write_text(f"<additional>\n    {_CAR_VTYPE.format(factor=1.0, dev=0.1)}\n</additional>\n")
    tools = Path(sumo.SUMO_HOME) / "tools"
    run_tool([sys.executable, str(tools / "randomTrips.py"), "-n", str(folder / "grid.net.xml"), "-o", str(folder / "grid.trips.xml"),
               "-r", str(folder / "grid.rou.xml"), "--additional-files", str(folder / "car.add.xml"), "--trip-attributes", 'type="car"',
               "-e", f"{trips_until:g}", "-p", f"{period:g}", "--seed", str(seed), "--min-distance", f"{2 * block_length:g}",
               "--validate", "--fringe-factor", "5"], "randomTrips.py")
    return _sumocfg(folder / "city_grid.sumocfg", net="grid.net.xml", routes="grid.rou.xml", step_length=step_length,
                    end=None, outputs={"tripinfo-output": "tripinfo.xml", **(outputs or {})})


def build_highway(folder: str | os.PathLike, *, vehicles: int, length: float = 10_000.0, lanes: int = 3, speed: float = 33.33,
                  depart_speed: float = 20.0, duration: float = 60.0, seed: int = 0, step_length: float = 0.1) -> Path:
    """A straight highway (``netconvert``) with ``vehicles`` cars of vType ``car`` (SUMO's IDM)
    spread along it at t = 0 (staggered across the lanes), and an inflow at its start that replaces those that leave, so about
    ``vehicles`` are on the road for ``duration`` s. Returns the ``.sumocfg``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "highway.nod.xml").write_text(f'<nodes>\n    <node id="start" x="0" y="0"/>\n    <node id="end" x="{length:g}" y="0"/>\n</nodes>\n')
    (folder / "highway.edg.xml").write_text(f'<edges>\n    <edge id="highway" from="start" to="end" numLanes="{lanes}" speed="{speed:g}"/>\n</edges>\n')
    run_tool([sumo_binary("netconvert"), "-n", str(folder / "highway.nod.xml"), "-e", str(folder / "highway.edg.xml"),
               "-o", str(folder / "highway.net.xml"), "--no-turnarounds", "true"], "netconvert")
    rng = np.random.default_rng(seed)
    per_lane = int(np.ceil(vehicles / lanes))
    spacing = (length - 100.0) / per_lane
    lines = ['<routes>\n', f'    {_CAR_VTYPE.format(factor=1.0, dev=0.0)}\n', '    <route id="r" edges="highway"/>\n']
    placed = []
    for k in range(vehicles):
        lane, slot = k % lanes, k // lanes
        # Staggered across lanes (a lane's cars sit between the next lane's), not side by side:
        # cars that start abreast at one speed keep each other's lanes blocked for minutes.
        pos = length - 50.0 - (slot + lane / lanes) * spacing - rng.uniform(0.0, 0.2 * spacing / lanes)
        placed.append((pos, lane))
    for k, (pos, lane) in enumerate(placed):
        lines.append(f'    <vehicle id="v{k}" type="car" route="r" depart="0" departPos="{pos:.2f}" departLane="{lane}" departSpeed="max"/>\n')
    # Vehicles leave the end at about lanes × density × speed; the same inflow enters at the start.
    inflow = lanes * (per_lane / length) * depart_speed * 3600.0
    lines.append(f'    <flow id="in" type="car" route="r" begin="0" end="{duration:g}" vehsPerHour="{inflow:.0f}" departLane="random" departSpeed="max"/>\n')
    lines.append('</routes>\n')
    (folder / "highway.rou.xml").write_text("".join(lines))
    return _sumocfg(folder / "highway.sumocfg", net="highway.net.xml", routes="highway.rou.xml", step_length=step_length,
                    end=duration, outputs={}, extra='        <max-depart-delay value="5"/>\n')


def build_on_ramp(folder: str | os.PathLike, *, main_flow: float = 3000.0, trucks: float = 200.0, ramp_flow: float = 500.0,
                  off_share: float = 0.1, demand_until: float = 600.0, end: float = 900.0, seed: int = 0, step_length: float = 0.1,
                  car_type: str | None = None, additional: tuple[str | os.PathLike, ...] = ()) -> Path:
    """A 2-lane motorway (33.33 m/s, then 27.78 m/s from the merge on) that a 1-lane on-ramp
    (22.22 m/s) joins over a 300 m auxiliary lane, which ends (its cars must merge), and an
    off-ramp 1 km further on (``netconvert``). Demand until ``demand_until`` s: ``main_flow``
    veh/h on the mainline, ``trucks`` of them trucks, ``off_share`` of the cars leaving by the
    off-ramp, and ``ramp_flow`` veh/h from the ramp; the run ends at ``end`` s. Cars are of
    vType ``car`` (SUMO's IDM) unless ``car_type`` names another one (or a vTypeDistribution),
    defined in the ``additional`` files (e.g. calibrated ``profiles.xml``). Returns the
    ``.sumocfg`` (tripinfo output)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    nodes = ('    <node id="in" x="0" y="0"/>\n    <node id="merge_start" x="1500" y="0"/>\n    <node id="merge_end" x="1800" y="0"/>\n'
             '    <node id="diverge" x="2800" y="0"/>\n    <node id="out" x="3800" y="0"/>\n    <node id="ramp_start" x="1000" y="-150"/>\n'
             '    <node id="off_end" x="3300" y="-150"/>\n')
    edges = ('    <edge id="main_in" from="in" to="merge_start" numLanes="2" speed="33.33"/>\n'
             '    <edge id="ramp" from="ramp_start" to="merge_start" numLanes="1" speed="22.22"/>\n'
             '    <edge id="merge" from="merge_start" to="merge_end" numLanes="3" speed="27.78"/>\n'
             '    <edge id="main" from="merge_end" to="diverge" numLanes="2" speed="27.78"/>\n'
             '    <edge id="main_out" from="diverge" to="out" numLanes="2" speed="27.78"/>\n'
             '    <edge id="off" from="diverge" to="off_end" numLanes="1" speed="22.22"/>\n')
    # The auxiliary lane (merge_0) has no successor: its cars must change to the mainline.
    connections = ('    <connection from="main_in" to="merge" fromLane="0" toLane="1"/>\n'
                   '    <connection from="main_in" to="merge" fromLane="1" toLane="2"/>\n    <connection from="ramp" to="merge" fromLane="0" toLane="0"/>\n'
                   '    <connection from="merge" to="main" fromLane="1" toLane="0"/>\n    <connection from="merge" to="main" fromLane="2" toLane="1"/>\n'
                   '    <connection from="main" to="off" fromLane="0" toLane="0"/>\n    <connection from="main" to="main_out" fromLane="0" toLane="0"/>\n'
                   '    <connection from="main" to="main_out" fromLane="1" toLane="1"/>\n')
    _net(folder, "ramp", nodes, edges, connections)
    for f in map(Path, additional):
        if not f.is_file():
            raise ScenarioError(f"{f}: no such additional file for the on-ramp scenario")
    for name, value in (("main_flow", main_flow), ("trucks", trucks), ("ramp_flow", ramp_flow)):
        if not (np.isfinite(value) and value >= 0):
            raise ScenarioError(f"on-ramp: {name}={value!r} must be a flow ≥ 0 veh/h")
    if trucks > main_flow:
        raise ScenarioError(f"on-ramp: trucks={trucks!r} exceeds main_flow={main_flow!r} (trucks are part of the mainline's flow)")
    if not 0.0 <= off_share < 1.0:
        raise ScenarioError(f"on-ramp: off_share={off_share!r} must be in [0, 1)")
    car = car_type or "car"
    cars = main_flow - trucks
    lines = ['<routes>\n', f'    {_CAR_VTYPE.format(factor=1.0, dev=0.1)}\n',
             '    <vType id="truck" vClass="truck" carFollowModel="IDM" accel="1.0" decel="4.0" emergencyDecel="7" tau="1.5" minGap="3" '
             'length="12" maxSpeed="25" speedDev="0.05"/>\n',
             '    <route id="through" edges="main_in merge main main_out"/>\n    <route id="exit" edges="main_in merge main off"/>\n'
             '    <route id="onramp" edges="ramp merge main main_out"/>\n',
             f'    <flow id="main" type={quoteattr(car)} route="through" begin="0" end="{demand_until:g}" vehsPerHour="{cars * (1 - off_share):.6g}" '
             'departLane="random" departSpeed="max"/>\n',
             f'    <flow id="exit" type={quoteattr(car)} route="exit" begin="0" end="{demand_until:g}" vehsPerHour="{cars * off_share:.6g}" '
             'departLane="random" departSpeed="max"/>\n',
             f'    <flow id="truck" type="truck" route="through" begin="0" end="{demand_until:g}" vehsPerHour="{trucks:.6g}" departLane="random" departSpeed="max"/>\n',
             f'    <flow id="ramp" type={quoteattr(car)} route="onramp" begin="0" end="{demand_until:g}" vehsPerHour="{ramp_flow:.6g}" departSpeed="max"/>\n',
             '</routes>\n']
    lines = [line for line in lines if 'vehsPerHour="0"' not in line]  # SUMO refuses a flow of 0 veh/h
    (folder / "ramp.rou.xml").write_text("".join(lines))
    return _traffic_cfg(folder, "ramp", tuple(map(Path, additional)), step_length, end, {"tripinfo-output": "tripinfo.xml"})


# --------------------------------------------------------------------------------------------
# The classic traffic experiments (``driverstyle traffic``): ring, straight road, on-ramp
# --------------------------------------------------------------------------------------------

#: m, the length of a vehicle of SUMO's default passenger type (``DEFAULT_VEHTYPE``).
DEFAULT_CAR_LENGTH = 5.0
#: m, SUMO's default minGap: the bumper-to-bumper distance at which cars are inserted, at least.
DEFAULT_MIN_GAP = 2.5


@dataclass(frozen=True, kw_only=True)
class TrafficVehicle:
    """One vehicle of a built experiment: its id, vType and where it starts (``depart_pos`` m on
    its first edge, ``offset`` m along the road or ring from the ring's origin)."""

    vid: str
    vtype: str
    offset: float
    depart_speed: float | str = 0.0  # m/s, or one of SUMO's words ("max": the highest safe speed)


def _net(folder: Path, name: str, nodes: str, edges: str, connections: str = "", extra: tuple[str, ...] = ()) -> Path:
    (folder / f"{name}.nod.xml").write_text(f"<nodes>\n{nodes}</nodes>\n")
    (folder / f"{name}.edg.xml").write_text(f"<edges>\n{edges}</edges>\n")
    args = [sumo_binary("netconvert"), "-n", str(folder / f"{name}.nod.xml"), "-e", str(folder / f"{name}.edg.xml"),
            "-o", str(folder / f"{name}.net.xml"), "--no-turnarounds", "true", *extra]
    if connections:
        (folder / f"{name}.con.xml").write_text(f"<connections>\n{connections}</connections>\n")
        args += ["-x", str(folder / f"{name}.con.xml")]
    run_tool(args, "netconvert")
    return folder / f"{name}.net.xml"


def _vehicle_xml(v: TrafficVehicle, route: str, edge_pos: float, extra: str = "", children: str = "") -> str:
    head = (f'    <vehicle id={quoteattr(v.vid)} type={quoteattr(v.vtype)} route={quoteattr(route)} depart="0" '
            f'departPos="{edge_pos:.3f}" departSpeed="{v.depart_speed if isinstance(v.depart_speed, str) else f"{v.depart_speed:.3f}"}"{extra}')
    return f"{head}>\n{children}    </vehicle>\n" if children else f"{head}/>\n"


def build_ring(folder: str | os.PathLike, *, length: float, vtypes: list[str], speed: float, duration: float,
               vtype_xml: str = "", additional: tuple[Path, ...] = (), perturb_stop: float = 3.0, edges: int = 8,
               step_length: float = 0.1, outputs: dict[str, str] | None = None) -> tuple[Path, list[TrafficVehicle]]:
    """A single-lane ring of ``length`` m (``edges`` straight edges of equal, given length, no
    internal links, so the lanes' lengths add up to ``length`` exactly), limit ``speed`` m/s, with
    one car per entry of ``vtypes`` spaced evenly and at rest at t = 0, cars driving round until
    ``duration`` s. The first car stops for ``perturb_stop`` s (a SUMO ``<stop>``) half a lap
    from where it starts: Sugiyama's perturbation. ``vtype_xml`` (vType elements) goes into the
    routes file, ``additional`` files (e.g. ``profiles.xml``) into the config. Returns the
    ``.sumocfg`` and the vehicles (``offset``: start position along the ring, m, in the driving
    direction)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = len(vtypes)
    piece = length / edges
    radius = length / (2 * np.pi)
    angles = np.linspace(0.0, 2 * np.pi, edges, endpoint=False)
    nodes = "".join(f'    <node id="n{i}" x="{radius * np.cos(a):.3f}" y="{radius * np.sin(a):.3f}"/>\n' for i, a in enumerate(angles))
    edge_xml = "".join(f'    <edge id="e{i}" from="n{i}" to="n{(i + 1) % edges}" numLanes="1" speed="{speed:g}" length="{piece:.6f}"/>\n'
                       for i in range(edges))
    _net(folder, "ring", nodes, edge_xml, extra=("--no-internal-links", "true"))
    laps = int(np.ceil(duration * max(speed, 1.0) * 1.5 / length)) + 2  # more laps than any car can drive
    lines = ['<routes>\n', vtype_xml]
    for i in range(edges):
        order = " ".join(f"e{(i + j) % edges}" for j in range(edges))
        lines.append(f'    <route id="r{i}" edges="{order}" repeat="{laps}"/>\n')
    vehicles = []
    for j, vtype in enumerate(vtypes):
        v = TrafficVehicle(vid=f"c{j:03d}", vtype=vtype, offset=j * length / n)
        vehicles.append(v)
        e = min(int(v.offset // piece), edges - 1)
        children = ""
        if j == 0 and perturb_stop > 0:
            stop_edge = (e + edges // 2) % edges
            children = f'        <stop lane="e{stop_edge}_0" endPos="{piece / 2:.3f}" duration="{perturb_stop:g}"/>\n'
        lines.append(_vehicle_xml(v, f"r{e}", v.offset - e * piece, children=children))
    lines.append("</routes>\n")
    (folder / "ring.rou.xml").write_text("".join(lines))
    return _traffic_cfg(folder, "ring", additional, step_length, duration, outputs), vehicles


def _traffic_cfg(folder: Path, name: str, additional: tuple[Path, ...], step_length: float, duration: float,
                 outputs: dict[str, str] | None) -> Path:
    extra = ""
    if additional:
        extra = f'        <additional-files value={quoteattr(",".join(str(Path(a).resolve()) for a in additional))}/>\n'
    cfg = _sumocfg(folder / f"{name}.sumocfg", net=f"{name}.net.xml", routes=f"{name}.rou.xml", step_length=step_length,
                   end=duration, outputs=outputs or {})
    if extra:  # additional files belong in <input>
        cfg.write_text(cfg.read_text().replace("    </input>\n", extra + "    </input>\n", 1))
    return cfg


def build_straight(folder: str | os.PathLike, *, length: float, vtypes: list[str], spacing: float, speed: float,
                   duration: float, depart_speed: float, head_vtype: str, follower_speeds: list[float | str] | None = None, head_waypoints: tuple[tuple[float, float, float], ...] = (),
                   vtype_xml: str = "", additional: tuple[Path, ...] = (), step_length: float = 0.1,
                   outputs: dict[str, str] | None = None) -> tuple[Path, list[TrafficVehicle]]:
    """A straight single-lane road of ``length`` m (limit ``speed`` m/s) with a head car of
    vType ``head_vtype`` and one follower per entry of ``vtypes`` behind it, ``spacing`` m
    apart (front to front) at ``depart_speed`` m/s at t = 0 (the followers at ``follower_speeds``
    if given: SUMO refuses to insert a car faster than its desired speed). ``head_waypoints``: (start m, end
    m, speed m/s) stretches of the road the head drives at that speed (SUMO waypoints: it brakes
    before a stretch at its vType's decel and accelerates after it at its accel), a speed
    profile in space. Returns the ``.sumocfg`` and the vehicles, the head first (``offset``: its
    start position on the road, m)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _net(folder, "road", '    <node id="a" x="0" y="0"/>\n' f'    <node id="b" x="{length:g}" y="0"/>\n',
         f'    <edge id="road" from="a" to="b" numLanes="1" speed="{speed:g}"/>\n')
    head_pos = spacing * len(vtypes) + 10.0
    if head_pos >= length:
        raise ScenarioError(f"a straight road of {length:g} m is too short for {len(vtypes)} followers {spacing:g} m apart")
    lines = ['<routes>\n', vtype_xml, '    <route id="r" edges="road"/>\n']
    waypoints = "".join(f'        <stop lane="road_0" startPos="{a:.3f}" endPos="{b:.3f}" speed="{v:.4f}"/>\n' for a, b, v in head_waypoints)
    head = TrafficVehicle(vid="head", vtype=head_vtype, offset=head_pos, depart_speed=depart_speed)
    vehicles = [head]
    lines.append(_vehicle_xml(head, "r", head_pos, children=waypoints))
    for j, vtype in enumerate(vtypes):
        v = TrafficVehicle(vid=f"f{j + 1:03d}", vtype=vtype, offset=head_pos - (j + 1) * spacing,
                           depart_speed=depart_speed if follower_speeds is None else follower_speeds[j])
        vehicles.append(v)
        lines.append(_vehicle_xml(v, "r", v.offset))
    lines.append("</routes>\n")
    (folder / "road.rou.xml").write_text("".join(lines))
    return _traffic_cfg(folder, "road", additional, step_length, duration, outputs), vehicles


#: m, lengths of the on-ramp bottleneck: mainline before the merge, the auxiliary lane, after it; the ramp.
ONRAMP_UPSTREAM, ONRAMP_AUXILIARY, ONRAMP_DOWNSTREAM, ONRAMP_RAMP = 2000.0, 300.0, 1500.0, 300.0
#: m after the auxiliary lane's end where the downstream detectors (E1, one per lane) sit.
ONRAMP_DETECTOR = 500.0


def build_onramp(folder: str | os.PathLike, *, main_vtypes: list[str], ramp_vtypes: list[str], main_flow: float, ramp_flow: float,
                 demand_duration: float, end: float, speed: float = 33.33, ramp_speed: float = 22.22,
                 vtype_xml: str = "", additional: tuple[Path, ...] = (), detector_period: float = 60.0, step_length: float = 0.1,
                 outputs: dict[str, str] | None = None) -> Path:
    """A 2-lane motorway (limit ``speed`` m/s) with a 1-lane on-ramp (``ramp_speed``) joining
    over a 3rd, auxiliary lane of :data:`ONRAMP_AUXILIARY` m that ends (its cars must merge
    left), then 2 lanes on. ``main_flow`` and ``ramp_flow`` veh/h enter for ``demand_duration``
    s, evenly spaced, each vehicle's vType the next of ``main_vtypes`` / ``ramp_vtypes``
    (cycled); the run ends at ``end`` s or when all have arrived. E1 detectors (``e1.xml``,
    ``detector_period`` s intervals) on both downstream lanes :data:`ONRAMP_DETECTOR` m after the
    merge. Mainline vehicles are ``m.<k>``, ramp vehicles ``r.<k>``. Returns the ``.sumocfg``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    x1, x2 = ONRAMP_UPSTREAM, ONRAMP_UPSTREAM + ONRAMP_AUXILIARY
    x3 = x2 + ONRAMP_DOWNSTREAM
    nodes = (f'    <node id="a" x="0" y="0"/>\n    <node id="m1" x="{x1:g}" y="0"/>\n    <node id="m2" x="{x2:g}" y="0"/>\n'
             f'    <node id="b" x="{x3:g}" y="0"/>\n    <node id="r" x="{x1 - ONRAMP_RAMP * 0.98:g}" y="-{ONRAMP_RAMP * 0.2:g}"/>\n')
    edges = (f'    <edge id="up" from="a" to="m1" numLanes="2" speed="{speed:g}"/>\n'
             f'    <edge id="ramp" from="r" to="m1" numLanes="1" speed="{ramp_speed:g}"/>\n'
             f'    <edge id="aux" from="m1" to="m2" numLanes="3" speed="{speed:g}"/>\n'
             f'    <edge id="down" from="m2" to="b" numLanes="2" speed="{speed:g}"/>\n')
    connections = ('    <connection from="up" to="aux" fromLane="0" toLane="1"/>\n    <connection from="up" to="aux" fromLane="1" toLane="2"/>\n'
                   '    <connection from="ramp" to="aux" fromLane="0" toLane="0"/>\n'
                   '    <connection from="aux" to="down" fromLane="1" toLane="0"/>\n    <connection from="aux" to="down" fromLane="2" toLane="1"/>\n')
    _net(folder, "onramp", nodes, edges, connections)
    lines = ['<routes>\n', vtype_xml, '    <route id="main" edges="up aux down"/>\n', '    <route id="on" edges="ramp aux down"/>\n']
    departures = []
    for prefix, route, flow, types in (("m", "main", main_flow, main_vtypes), ("r", "on", ramp_flow, ramp_vtypes)):
        count = int(np.floor(flow * demand_duration / 3600.0))
        for k in range(count):
            departures.append((k * 3600.0 / flow, f"{prefix}.{k}", route, types[k % len(types)]))
    for t, vid, route, vtype in sorted(departures):
        lines.append(f'    <vehicle id="{vid}" type={quoteattr(vtype)} route="{route}" depart="{t:.2f}" departLane="best" departSpeed="max"/>\n')
    lines.append("</routes>\n")
    (folder / "onramp.rou.xml").write_text("".join(lines))
    (folder / "detectors.add.xml").write_text(
        "<additional>\n" + "".join(f'    <inductionLoop id="down_{i}" lane="down_{i}" pos="{ONRAMP_DETECTOR:g}" period="{detector_period:g}" file="e1.xml"/>\n'
                                   for i in range(2)) + "</additional>\n")
    return _traffic_cfg(folder, "onramp", (*additional, folder / "detectors.add.xml"), step_length, end, outputs)
