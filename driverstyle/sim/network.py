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
learned driver's gap, so it binds at junctions, red lights and near-collisions only. How often
it did bind is counted (:attr:`NetworkSim.interventions`), so a policy that leans on it shows.

State is read in batches: every vehicle is subscribed once at departure, and one
``getAllSubscriptionResults`` per step returns them all; per-vehicle calls happen only at
departure (type, once per vType) and to set the controlled vehicles' speeds.
"""

from __future__ import annotations

import os
import re
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from driverstyle.sim.sumo import _ensure_sumo_home, sumo_binary
from driverstyle.types import DriverstyleError, ScenarioError, SimulationError

#: Speed mode of a controlled vehicle (TraCI bits): 1 regard the safe speed (junctions, red
#: lights, stops, the envelope vType's Krauss bound), 8 regard right of way at intersections,
#: 16 brake hard rather than pass a red light; bits 2 and 4 (max accel / decel) off.
SPEED_MODE_ENVELOPE = 0b11001
ENVELOPE_BASE_TYPE = "driverstyle_envelope"
ENVELOPE_SUFFIX = "@driverstyle"
#: vTypes SUMO defines without a routes file.
SUMO_DEFAULT_TYPES = frozenset({"DEFAULT_VEHTYPE", "DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE", "DEFAULT_CONTAINERTYPE", "DEFAULT_TAXITYPE", "DEFAULT_RAILTYPE"})
SUMO_DEFAULT_STEP = 1.0  # s, SUMO's step-length when the config gives none
LEADER_LOOKAHEAD = 200.0  # m, leader search distance of the subscriptions (the table's GAP_RANGE)
_EMERGENCY_BRAKING = re.compile(r"performs emergency braking")
_INTERVENTION_TOLERANCE = 0.05  # m/s; a speed this much below the command is SUMO's, not the controller's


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


def config_vtypes(config: SumoConfig) -> set[str]:
    """Every vType (and vTypeDistribution) id the config's route and additional files define,
    plus SUMO's default types; streamed, so large routes files cost no memory."""
    found = set(SUMO_DEFAULT_TYPES)
    for f in (*config.route_files, *config.additional_files):
        try:
            for _, element in ET.iterparse(f, events=("end",)):
                if element.tag in ("vType", "vTypeDistribution") and element.get("id"):
                    found.add(element.get("id"))
                    # A distribution's members are types too.
                if element.tag in ("vehicle", "flow", "trip", "route"):
                    element.clear()
        except ET.ParseError as exc:
            raise ScenarioError(f"{f}: not a readable SUMO input (XML error: {exc})") from None
    return found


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


class NetworkSim:
    """One libsumo run of a user's config. Events (departures, arrivals) come from a simulation
    subscription; vehicle state from vehicle subscriptions, all read in one call per step.

    >>> sim = NetworkSim(config, outdir, seed=0)          # doctest: +SKIP
    >>> while sim.running(): departed = sim.step()
    """

    _active: "NetworkSim | None" = None

    def __init__(self, config: SumoConfig, workdir: Path, *, seed: int, end: float | None = None, extra_args: tuple[str, ...] = ()) -> None:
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
        # A tracked vehicle (controlled or recorded) publishes these; every other vehicle only
        # its speed, which its followers need as their leader speed.
        self.tracked_vars = (libsumo.VAR_SPEED, libsumo.VAR_LANE_INDEX, libsumo.VAR_DISTANCE,
                             libsumo.VAR_ALLOWED_SPEED, libsumo.VAR_LEADER)
        libsumo.simulation.subscribe([libsumo.VAR_DEPARTED_VEHICLES_IDS, libsumo.VAR_ARRIVED_VEHICLES_IDS,
                                      libsumo.VAR_COLLIDING_VEHICLES_NUMBER, libsumo.VAR_TELEPORT_STARTING_VEHICLES_NUMBER,
                                      libsumo.VAR_MIN_EXPECTED_VEHICLES, libsumo.VAR_TIME])
        self._sim_results = libsumo.simulation.getSubscriptionResults()
        self._results: dict = {}
        self._min_gap_of_type: dict[str, float] = {}
        self._envelope_of_type: dict[str, str] = {}
        self.inserted = self.arrived = self.collisions = self.colliding_vehicles = self.teleports = 0
        self.vehicle_updates = 0  # Σ over steps of vehicles on the network
        self.interventions = 0  # controlled vehicle-steps whose speed SUMO's safe speed lowered
        self.running_max = 0
        self._running = 0
        self._commanded: tuple[list[str], np.ndarray] | None = None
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

    def min_gap(self, type_id: str) -> float:
        """minGap (m) of a vType, queried once per type: SUMO's leader distance excludes it."""
        if type_id not in self._min_gap_of_type:
            self._min_gap_of_type[type_id] = float(self._lib.vehicletype.getMinGap(type_id))
        return self._min_gap_of_type[type_id]

    def track(self, vid: str) -> None:
        """Subscribe a departed vehicle to the full state (speed, lane, distance, limit, leader)."""
        self._lib.vehicle.subscribe(vid, self.tracked_vars, parameters={self._lib.VAR_LEADER: LEADER_LOOKAHEAD})

    def publish_speed(self, vid: str) -> None:
        """Subscribe an untracked vehicle to its speed only (its followers' leader speed)."""
        self._lib.vehicle.subscribe(vid, (self._lib.VAR_SPEED,))

    def take_control(self, vid: str, type_id: str) -> None:
        """Hand a departed vehicle's car-following to the controller (see the module docstring)."""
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
            self._min_gap_of_type[envelope] = self.min_gap(type_id)
        lib.vehicle.setType(vid, envelope)  # keeps the vehicle's own speed factor
        lib.vehicle.setSpeedMode(vid, SPEED_MODE_ENVELOPE)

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
            self.colliding_vehicles += int(r[lib.VAR_COLLIDING_VEHICLES_NUMBER])
            self.collisions += len(lib.simulation.getCollisions())  # rare: one query then
        self.teleports += int(r[lib.VAR_TELEPORT_STARTING_VEHICLES_NUMBER])
        self._running += len(departed) - len(arrived)
        self.running_max = max(self.running_max, self._running)
        self.vehicle_updates += self._running
        return departed, set(arrived)

    def read(self) -> None:
        """The one batch read of every subscribed vehicle for this step (after :meth:`step` and
        the departures' subscriptions)."""
        self._results = self._lib.vehicle.getAllSubscriptionResults()
        if self._commanded is not None:
            ids, target = self._commanded
            speed = np.array([self._results[v][self._lib.VAR_SPEED] if v in self._results else np.inf for v in ids])
            self.interventions += int(np.count_nonzero(speed < target - _INTERVENTION_TOLERANCE))
            self._commanded = None

    def state(self, ids: list[str], min_gap: np.ndarray) -> StepState:
        """The batch-read state of tracked vehicles ``ids``; ``min_gap`` (m) per vehicle is added
        to SUMO's leader distance to make the table's bumper-to-bumper gap."""
        lib, results = self._lib, self._results
        n = len(ids)
        speed = np.full(n, np.nan)
        lane = np.full(n, -1, dtype=np.int64)
        distance = np.full(n, np.nan)
        allowed = np.full(n, np.nan)
        dist = np.full(n, np.nan)
        leader_speed = np.full(n, np.nan)
        k_speed, k_lane, k_dist, k_allowed, k_leader = self.tracked_vars
        for i, vid in enumerate(ids):
            r = results.get(vid)
            if r is None:
                continue
            speed[i] = r[k_speed]
            lane[i] = r[k_lane]
            distance[i] = r[k_dist]
            allowed[i] = r[k_allowed]
            leader, d = r[k_leader]
            if leader:
                lr = results.get(leader)
                if lr is not None:
                    dist[i] = d
                    leader_speed[i] = lr[k_speed]
        present = (lane >= 0) & np.isfinite(speed)
        gap = dist + min_gap
        with np.errstate(invalid="ignore"):
            none = ~(gap <= LEADER_LOOKAHEAD)
        gap[none] = np.nan
        leader_speed[none] = np.nan
        return StepState(speed=speed, lane=lane, distance=distance, allowed_speed=allowed, gap=gap,
                         leader_speed=leader_speed, present=present)

    def command(self, ids: list[str], speed: np.ndarray) -> None:
        """Set the controlled vehicles' speeds for the next step (m/s)."""
        set_speed = self._lib.vehicle.setSpeed
        for vid, v in zip(ids, speed.tolist()):
            set_speed(vid, v)
        self._commanded = (ids, np.asarray(speed, dtype=float))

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
