"""``simulate``: learned drivers inside a user's own SUMO scenario, thousands at a time.

An *assignment* says which departing vehicles are learned and who drives them: a rule per vType
(``[vtype.car]``) and a ``[default]`` rule for every other vehicle, each with a ``share`` of the
vehicles (drawn per vehicle from the seed) and the ``drivers`` to draw from::

    [default]                       # vehicles of a type without its own rule
    share = 0.3                     # fraction of them that a learned driver takes, in [0, 1]
    drivers = "all"                 # every driver of the model, uniformly
    [vtype.car]
    drivers = "style:aggressive"    # the model's drivers of one style (share defaults to 1)
    [vtype.truck]
    drivers = { "i80-0400-0415:1003" = 2.0, "i80-0400-0415:1010" = 1.0 }   # ids with weights

Every step the learned vehicles' accelerations come from ONE batched forward of the policy
(:class:`~driverstyle.learn.model.MeanPolicy`, the mean action of :meth:`StyleBCModel.act`, with a
per-row driver index: each row with its driver's style and its own observation history); the
speeds are set through
libsumo (:mod:`driverstyle.sim.network`, which also says what SUMO keeps: traffic lights, right of
way, lane changes).

The speed-limit transfer
------------------------
A policy learned on a 30 m/s highway would drive a 14 m/s street as a highway. With a
``relative`` desired speed (the default; the one rule of :mod:`driverstyle.desired_speed`, which
``calibrate``'s export follows too) its inputs are made relative to the lane's limit by a
similarity transform: with ``k = max(1, V_ref / V_lane)`` (``V_ref`` the limit of the road the
model learned on: ``reference_speed`` if given, else the model's, kept by ``train`` from its
table's ``reference_speed`` column; ``V_lane`` the lane's limit for the vehicle) the policy sees
speeds and gaps multiplied by ``k`` and its acceleration is divided by ``k``; ``absolute`` keeps
``k = 1`` (the policy drives as learned, for the recording road itself). Lengths and speeds scaled alike keep time: the learned
time headway and the learned fraction of the limit carry over unchanged, while jam gaps and
accelerations shrink by ``1/k``. On roads as fast as the reference or faster, ``k = 1`` and the
policy drives exactly as learned. Whatever it asks, a learned vehicle never drives faster than
the lane's limit times its speed factor by its own acceleration (``min(v + a·dt,
V_lane·speedFactor)``); where a slower lane begins (a turn inside a junction), SUMO's safe
speed has already slowed it, and what remains above the new limit it brakes off at its vType's
comfortable deceleration.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from itertools import compress
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from driverstyle import __version__
from driverstyle.desired_speed import DEFAULT_MODE, DesiredSpeed, desired_speed_rule, transfer_scale
from driverstyle.learn.inference import MeanPolicy, one_thread
from driverstyle.learn.observation import features_from_arrays
from driverstyle.table import atomic_write
from driverstyle.tomlfile import read_toml
from driverstyle.types import DriverstyleError, ScenarioError, UnknownDriverError

#: m/s, the speed limit of the built-in car_following highway, where built-in models learn (a
#: model trained on its tables records it: the transfer's V_ref comes from the model).
REFERENCE_SPEED = 30.0
RECORD_CHOICES = ("learned", "all", "none")
_INTERVENTION_TOLERANCE = 0.05  # m/s; a speed this much below the command was SUMO's, not the policy's
_LANE_STREAM = 0x1A4E  # the learned lane changes' random stream, apart from the drivers' draws
_FLUSH_ROWS = 200_000  # rows buffered before a row group goes to disk: bounds the memory


class AssignmentError(DriverstyleError):
    """An assignment that names an unknown vType, driver or style, or a share outside [0, 1]."""


# --------------------------------------------------------------------------------------------
# Assignment
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Rule:
    """Which share of some vehicles is learned and from which drivers they are drawn.

    ``drivers``: ``"all"``, ``"style:NAME"``, a tuple of driver ids, or a tuple of
    ``(driver id, weight)`` pairs.
    """

    share: float = 1.0
    drivers: str | tuple = "all"
    where: str = "assignment"

    def __post_init__(self) -> None:
        if isinstance(self.share, bool) or not isinstance(self.share, (int, float)) or not 0.0 <= self.share <= 1.0:
            raise AssignmentError(f"{self.where}: share={self.share!r} is outside [0, 1]")
        d = self.drivers
        if isinstance(d, str):
            if not any(x.strip() for x in d.split(",")):
                raise AssignmentError(f"{self.where}: drivers={d!r}; valid: all, style:NAME, ID,ID,... or a table of ids and weights")
        elif not isinstance(d, tuple) or not d:
            raise AssignmentError(f"{self.where}: drivers={d!r} must be all, style:NAME, a list of ids or a table of ids and weights")
        else:
            for item in d:
                weight = item[1] if isinstance(item, tuple) else 1.0
                if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not (math.isfinite(weight) and weight > 0):
                    raise AssignmentError(f"{self.where}: driver weight {item!r} must be a positive number")

    def resolve(self, model) -> tuple[np.ndarray, np.ndarray]:
        """The model's driver indices this rule draws from, and their probabilities."""
        d = self.drivers
        if d == "all":
            ids, weights = list(model.driver_ids), None
        elif isinstance(d, str) and d.startswith("style:"):
            from driverstyle.drive import choose_drivers

            try:
                ids, weights = choose_drivers(model, style=d[len("style:"):]), None
            except UnknownDriverError as exc:
                raise UnknownDriverError(f"{self.where}: {exc}") from None
        else:
            items = [s.strip() for s in d.split(",") if s.strip()] if isinstance(d, str) else list(d)
            ids = [i[0] if isinstance(i, tuple) else str(i) for i in items]
            weights = [float(i[1]) if isinstance(i, tuple) else 1.0 for i in items]
        try:
            index = np.array([model.driver_index(i) for i in ids], dtype=np.int64)
        except UnknownDriverError as exc:
            raise UnknownDriverError(f"{self.where}: {exc}") from None
        if len(index) == 0:
            raise UnknownDriverError(f"{self.where}: the model knows no drivers")
        p = np.ones(len(index)) if weights is None else np.asarray(weights, dtype=float)
        return index, p / p.sum()

    def to_json(self):
        d = self.drivers
        return {"share": self.share, "drivers": d if isinstance(d, str) else [list(x) if isinstance(x, tuple) else x for x in d]}


@dataclass(frozen=True, kw_only=True)
class Assignment:
    """A rule per vType, and a default rule for the vehicles of every other type (None: they
    stay SUMO's)."""

    default: Rule | None = None
    vtypes: dict[str, Rule] = field(default_factory=dict)

    def rule_for(self, type_id: str) -> Rule | None:
        return self.vtypes.get(type_id, self.default)

    def to_json(self) -> dict:
        return {"default": None if self.default is None else self.default.to_json(),
                "vtypes": {k: r.to_json() for k, r in self.vtypes.items()}}


def _drivers_value(value, where: str):
    if isinstance(value, str):
        return value
    if isinstance(value, list):
        return tuple(str(v) for v in value)
    if isinstance(value, dict):
        return tuple((str(k), v) for k, v in value.items())
    raise AssignmentError(f"{where}: drivers={value!r}; valid: all, style:NAME, a list of ids or a table of ids and weights")


def _rule(table, where: str, *, default_share: float) -> Rule:
    if not isinstance(table, dict):
        raise AssignmentError(f"{where} must be a table with share and drivers")
    unknown = sorted(set(table) - {"share", "drivers"})
    if unknown:
        raise AssignmentError(f"{where}: unknown key {unknown[0]!r}; valid: share, drivers")
    return Rule(share=table.get("share", default_share), drivers=_drivers_value(table.get("drivers", "all"), where), where=where)


def load_assignment(path: str | os.PathLike) -> Assignment:
    """Read an assignment TOML file (see the module docstring)."""
    path = Path(path)
    raw = read_toml(path, AssignmentError, "assignment file")
    unknown = sorted(set(raw) - {"default", "vtype"})
    if unknown:
        raise AssignmentError(f"{path}: unknown section {unknown[0]!r}; valid: [default], [vtype.NAME]")
    vtypes = raw.get("vtype", {})
    if not isinstance(vtypes, dict):
        raise AssignmentError(f"{path}: vtype must be tables [vtype.NAME]")
    default = _rule(raw["default"], f"{path} [default]", default_share=1.0) if "default" in raw else None
    rules = {str(name): _rule(t, f"{path} [vtype.{name}]", default_share=1.0) for name, t in vtypes.items()}
    if default is None and not rules:
        raise AssignmentError(f"{path}: no [default] and no [vtype.NAME] rule: nothing would be learned")
    return Assignment(default=default, vtypes=rules)


def assignment_from_flags(*, share: float | None = None, drivers: str | None = None) -> Assignment:
    """``--share F --drivers all|style:NAME|ID,...``: one rule for every vehicle (share 1 by default)."""
    return Assignment(default=Rule(share=1.0 if share is None else share, drivers=drivers or "all", where="--share/--drivers"))


def _vehicle_draw(seed: int, vid: str) -> np.random.Generator:
    # One generator per vehicle from (seed, its id): the same vehicle gets the same draw whatever
    # else departs, and a larger share only adds learned vehicles.
    return np.random.default_rng([int(seed) % 2**63, zlib.crc32(vid.encode())])


# --------------------------------------------------------------------------------------------
# Scenario
# --------------------------------------------------------------------------------------------


def builtin_sumocfgs() -> dict[str, Path]:
    """Built-in scenarios that ``simulate`` can run: folders of ``sumo_scenarios`` with a
    ``<name>.sumocfg`` that brings its own demand."""
    from driverstyle.scenario import scenario_root

    found = {}
    for folder in sorted(p for p in scenario_root().iterdir() if p.is_dir()):
        cfg = folder / f"{folder.name}.sumocfg"
        if cfg.is_file() and "route-files" in cfg.read_text():
            found[folder.name] = cfg
    return found


def resolve_scenario(scenario: str | os.PathLike):
    """A ``.sumocfg`` path or a built-in name → the parsed :class:`~driverstyle.sim.network.SumoConfig`."""
    from driverstyle.sim.network import parse_sumocfg

    text = str(scenario)
    builtins = builtin_sumocfgs()
    if text in builtins and not Path(text).exists():
        return parse_sumocfg(builtins[text])
    path = Path(text)
    if path.suffix != ".sumocfg" and not path.is_file():
        raise ScenarioError(f"{text}: neither a .sumocfg file nor a built-in scenario; built-in: {', '.join(builtins) or 'none'}")
    return parse_sumocfg(path)


# --------------------------------------------------------------------------------------------
# The speed-limit transfer
# --------------------------------------------------------------------------------------------


def transfer_rule(model, desired_speed: str = DEFAULT_MODE, reference_speed: float | None = None) -> DesiredSpeed:
    """The transfer's rule (module docstring): V_ref = ``reference_speed`` if given, else the
    model's; ``relative`` with neither raises, naming ``--reference-speed``. ``k`` per vehicle is
    :func:`transfer_scale` (``driverstyle.desired_speed``) with the rule's V_ref, None for absolute."""
    return desired_speed_rule(desired_speed, given=reference_speed, recorded=model.reference_speed,
                              what="the model (trained on a table without one, or by an older driverstyle)")


def policy_features(speed: np.ndarray, gap: np.ndarray, leader_speed: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The policy's observation of vehicles in the scaled world: speeds and gaps × k (each of
    shape (n,) or (n, history+1); k per vehicle)."""
    kk = k if np.ndim(speed) == 1 else k[:, None]
    return features_from_arrays(np.nan_to_num(speed) * kk, gap * kk, leader_speed * kk)


def next_speed(speed: np.ndarray, scaled_accel: np.ndarray, k: np.ndarray, cap: np.ndarray, decel: np.ndarray, dt: float,
               *, comfortable: bool = True) -> np.ndarray:
    """The commanded speed (m/s): the policy's acceleration back in real units (÷ k), never
    below 0 and never accelerating above ``cap`` (the lane's limit × the vehicle's speed
    factor). A vehicle above the cap (its lane has just become slower) brakes toward it at
    ``decel`` (m/s², its vType's comfortable deceleration) rather than in one step.

    With ``comfortable`` (SUMO's safe speed on) the policy itself never brakes harder than
    ``decel``: harder braking is SUMO's safe speed's, which applies it only when a collision
    would follow otherwise, as in SUMO's own car-following models. The policies' IDM prior, like
    the IDM, asks for up to the cap's maximum deceleration when a car cuts in well inside its
    desired gap with nothing to fear (a faster car 11 m ahead at 27 m/s, on the bottleneck's
    merge), and SUMO logs each such step as an emergency braking. On ``traffic``'s bottleneck
    (the shared NGSIM drivers' default model): 23 warnings without this bound, 31 when the
    policy's own safety cap may still brake harder, 0 with it. The bound costs capacity there:
    SUMO's safe speed lowers 3.0 % of the learned steps against 0.4 %, and the discharge is 1,598
    against 2,130 veh/h/lane (queue 976 against 653 m), as a policy that asks for −9 m/s² brakes
    at ``decel`` for as long as the over-reaction lasts (an IDM prior that does not over-react,
    e.g. Kesting's ACC with its constant-acceleration heuristic, is the fix at the root)."""
    wanted = speed + scaled_accel / k * dt
    comfortable_floor = speed - decel * dt  # the speed after a step of braking at decel
    if comfortable:
        wanted = np.maximum(wanted, comfortable_floor)
    return np.clip(wanted, 0.0, np.maximum(cap, comfortable_floor))


def lane_change_yield(target: np.ndarray, speed: np.ndarray, sumo_speed: np.ndarray, commanded: np.ndarray, free: np.ndarray,
                      decel: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The commanded speeds (m/s) lowered where SUMO's own models asked a learned vehicle for
    less than it was set to, and which vehicles that was (bool).

    SUMO's lane-change model (LC2013) works through speeds: it asks the follower on the target
    lane to slow down so that a changing car fits in front ("informFollower"), and it slows a
    vehicle that must reach another lane (a lane that ends, the turn lane of its route) until a
    gap comes. Both are speed wishes applied inside SUMO's step, and a ``setSpeed`` overrides
    them: learned vehicles would never make room, nor drop back to find a gap. So where
    ``sumo_speed`` (what SUMO wanted for the step just done, its speed without TraCI) is below
    both ``commanded`` (what it was set to for that step) and ``free`` (SUMO's own free speed
    for that step, the speed before it plus the vType's acceleration × dt: a policy that
    accelerates harder than the vType is not held back by it), the next command is at most that wish,
    reached at no more than the vehicle's comfortable deceleration ``decel`` (m/s²) per step: a
    request to make room is a driver's choice, never an emergency brake (those stay with SUMO's
    safe speed and the policy's own cap). The wish is one step old (SUMO computes it inside the
    step), a tenth of a second at the usual step."""
    with np.errstate(invalid="ignore"):  # NaN: no wish (not controlled) or nothing commanded
        yielding = sumo_speed < np.minimum(commanded, free) - _INTERVENTION_TOLERANCE
    if not yielding.any():
        return target, yielding
    wish = np.maximum(sumo_speed, speed - decel * dt)
    return np.where(yielding, np.minimum(target, wish), target), yielding


def learned_lane_changes(model, sim, tracked, state, rows: np.ndarray, features: np.ndarray, k: np.ndarray,
                         rng: np.random.Generator) -> np.ndarray:
    """The lane-change head's decisions for the controlled vehicles ``rows`` of ``tracked`` at
    this step (+1 left, −1 right, 0 keep; int64), requested from SUMO.

    The head sees what it saw in training: the observation ``features`` the accelerations came
    from, and the neighbours on both sides (:meth:`NetworkSim.neighbours`), in the same scaled
    world (gaps and relative speeds × ``k``, the speed-limit transfer). The draw
    (:meth:`StyleBCModel.decide_lane_changes`) is one per step, at the model's dt, as the head's
    probabilities are per step (with the model's ``lane_decision_interval``, a decision per
    vehicle every interval at its own phase from its first controlled step), among the sides
    MOBIL's safety criterion leaves open in real units (the head's ``rule_inputs``), so that a
    drawn change is one the check after it passes.
    A decision is asked of SUMO only where that criterion holds
    (:func:`~driverstyle.lane_safety.safe_lane_requests`); SUMO executes it where it causes no
    immediate collision (:data:`~driverstyle.sim.sumo.LANE_CHANGE_MODE_LEARNED`), and keeps the
    strategic changes a route needs; the vehicles' speeds stay the policy's."""
    from driverstyle.learn.observation import LANE_INPUT_COLUMNS, lane_features_from_arrays
    from driverstyle.lane_safety import safe_lane_requests
    from driverstyle.types import LANE_SIDES, lane_exists_column

    ids = [tracked.ids[i] for i in rows.tolist()]
    where, vclass = state.row[rows], tracked.vclass[rows]
    columns = {c: np.empty(len(rows)) for c in LANE_INPUT_COLUMNS}
    for cls in dict.fromkeys(vclass.tolist()):  # one search per vClass (the lanes it may use)
        which = np.flatnonzero(vclass == cls)
        found = sim.neighbours([ids[i] for i in which.tolist()], where[which], cls)
        for c in LANE_INPUT_COLUMNS:
            columns[c][which] = found[c]
    flags = {lane_exists_column(side) for side in LANE_SIDES}
    real = np.column_stack([columns[c] for c in LANE_INPUT_COLUMNS])
    is_flag = np.array([c in flags for c in LANE_INPUT_COLUMNS])
    lanes = lane_features_from_arrays(np.where(is_flag, real, real * np.reshape(k, (-1, 1))))  # gaps and speeds × k, flags as they are
    since_decision = sim.time - tracked.decided_at[rows]
    with one_thread():
        # The head draws among the sides the safety rule leaves open in real units (the unscaled
        # gaps and speeds), those the check below passes, while its probabilities see the scaled world.
        decisions = model.decide_lane_changes(features, lanes, tracked.driver[rows] if model.uses_styles else None, rng=rng,
                                              since_change=sim.time - tracked.changed_at[rows], since_decision=since_decision,
                                              rule_inputs=(lane_features_from_arrays(real), state.speed[rows]))
    tracked.decided_at[rows[model.lane_decision_due(since_decision)]] = sim.time
    # Safety in real units: a decision the experts' criterion refuses is not asked for.
    decisions = safe_lane_requests(decisions, columns, state.speed[rows])
    sim.request_lane_changes(ids, decisions)
    return decisions


class _LaneLog:
    """The learned vehicles' lane changes per driver (a last slot for −1, the population): those
    SUMO executed (the lane index changed while the edge stayed; strategic ones included), those
    the head asked for, and the distance driven (m)."""

    def __init__(self, drivers: int) -> None:
        self.changes = np.zeros(drivers + 1, dtype=np.int64)
        self.requests = np.zeros(drivers + 1, dtype=np.int64)
        self.metres = np.zeros(drivers + 1)

    def moved(self, tracked, state, rows: np.ndarray, dt: float, t: float) -> None:
        lane, edge = state.lane[rows], state.edge[rows]
        changed = (edge == tracked.last_edge[rows]) & (lane != tracked.last_lane[rows]) & (edge >= 0)
        tracked.changed_at[rows[changed]] = t - dt  # started at the control step before (the table's lane_change row)
        slot = self._slots(tracked.driver[rows])
        # bincount rather than np.add.at: this runs every step for every learned vehicle.
        self.changes += np.bincount(slot, weights=changed, minlength=len(self.changes)).astype(np.int64)
        self.metres += np.bincount(slot, weights=np.nan_to_num(state.speed[rows]) * dt, minlength=len(self.metres))
        tracked.last_lane[rows], tracked.last_edge[rows] = lane, edge

    def asked(self, driver: np.ndarray, decisions: np.ndarray) -> None:
        self.requests += np.bincount(self._slots(driver), weights=decisions != 0, minlength=len(self.requests)).astype(np.int64)

    def _slots(self, driver: np.ndarray) -> np.ndarray:
        """Each driver index's slot (−1, the population, is the last)."""
        return np.where(driver < 0, len(self.changes) - 1, driver)

    def by_style(self, model) -> dict[str, dict]:
        """Per style (``population`` for −1, ``""`` for drivers without one): ``changes``,
        ``requests``, ``km`` and ``per_km`` (executed changes per km)."""
        out: dict[str, dict] = {}
        names = [model.driver_styles.get(d) or "" for d in model.driver_ids] + ["population"]
        for name, changes, requests, metres in zip(names, self.changes, self.requests, self.metres):
            if metres <= 0:
                continue
            row = out.setdefault(name, {"changes": 0, "requests": 0, "km": 0.0})
            row["changes"] += int(changes)
            row["requests"] += int(requests)
            row["km"] += float(metres) / 1000.0
        for row in out.values():
            row["per_km"] = row["changes"] / row["km"] if row["km"] > 0 else None
        return dict(sorted(out.items()))


# --------------------------------------------------------------------------------------------
# The trajectory table, streamed
# --------------------------------------------------------------------------------------------


class TrajectoryStream:
    """Rows of the trajectory table, a row group to disk every :data:`_FLUSH_ROWS` rows.

    A sample at time t is written when the vehicle's next sample (``every`` steps later) is
    known, with ``accel = (v[t + every·dt] − v[t]) / (every·dt)``: the table's contract holds at
    any decimation. A vehicle's last sample (it arrived) has no successor and is not written.
    """

    FLOAT_COLUMNS = ("t", "position", "speed", "accel", "gap", "leader_speed")

    def __init__(self, path: Path) -> None:
        import pyarrow as pa

        self.path = path
        self.schema = pa.schema([
            ("driver_id", pa.string()), ("episode_id", pa.string()), ("t", pa.float64()), ("position", pa.float64()),
            ("lane", pa.int64()), ("speed", pa.float64()), ("accel", pa.float64()), ("gap", pa.float64()),
            ("leader_speed", pa.float64()), ("style", pa.string()), ("source", pa.string()),
            ("vehicle_id", pa.string()), ("vtype", pa.string()), ("learned", pa.bool_()),
        ])
        self._writer = None
        self._chunks: list[dict] = []
        self._buffered = 0
        self.rows = 0
        # Per recorded episode (one contiguous stretch of one vehicle): its strings, by key.
        self.names: list[tuple[str, str, str, str, str, bool]] = []

    def add(self, keys: np.ndarray, **columns: np.ndarray) -> None:
        if len(keys) == 0:
            return
        self._chunks.append({"key": keys, **columns})
        self._buffered += len(keys)
        if self._buffered >= _FLUSH_ROWS:
            self.flush()

    def flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._chunks:
            return
        cat = {name: np.concatenate([c[name] for c in self._chunks]) for name in self._chunks[0]}
        self._chunks, self._buffered = [], 0
        names = list(zip(*self.names))
        strings = [pa.array(col, type=pa.bool_() if j == 5 else pa.string()) for j, col in enumerate(names)]
        take = pa.array(cat["key"])
        driver, episode, style, vehicle, vtype, learned = (s.take(take) for s in strings)
        table = pa.table({
            "driver_id": driver, "episode_id": episode,
            **{c: pa.array(cat[c]) for c in ("t", "position")},
            "lane": pa.array(cat["lane"].astype(np.int64)),
            **{c: pa.array(cat[c], from_pandas=True) for c in ("speed", "accel", "gap", "leader_speed")},
            "style": style, "source": pa.array(["sumo"] * len(take), type=pa.string()),
            "vehicle_id": vehicle, "vtype": vtype, "learned": learned,
        }, schema=self.schema)
        if self._writer is None:
            self._writer = pq.ParquetWriter(self.path, self.schema)
        self._writer.write_table(table)
        self.rows += len(take)

    def close(self) -> int:
        self.flush()
        if self._writer is not None:
            self._writer.close()
        return self.rows


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


@dataclass
class _Tracked:
    """The tracked vehicles (controlled, or recorded), as parallel arrays in one order."""

    history: int
    ids: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        h = self.history + 1
        self.learned = np.zeros(0, dtype=bool)
        self.driver = np.zeros(0, dtype=np.int64)
        self.min_gap = np.zeros(0)
        self.speed_factor = np.zeros(0)
        self.decel = np.zeros(0)  # m/s², the vType's comfortable deceleration
        self.accel = np.zeros(0)  # m/s², the vType's maximum acceleration (SUMO's free-speed bound)
        self.last_speed = np.zeros(0)  # m/s read the step before (NaN: none)
        self.record = np.zeros(0, dtype=bool)
        self.fresh = np.zeros(0, dtype=bool)  # history not yet filled
        self.commanded = np.zeros(0)  # m/s set for this step (NaN: none)
        self.hist = {k: np.zeros((0, h)) for k in ("speed", "gap", "leader")}
        self.key = np.zeros(0, dtype=np.int64)  # episode key in the stream
        self.prev = {k: np.zeros(0) for k in ("t", "position", "speed", "gap", "leader_speed")}
        self.prev_lane = np.zeros(0, dtype=np.int64)
        self.vclass = np.zeros(0, dtype=object)  # SUMO vClass (the lanes a vehicle may change to)
        self.last_lane = np.zeros(0, dtype=np.int64)  # lane index and edge at the last control step (−1: none)
        self.last_edge = np.zeros(0, dtype=np.int64)
        self.changed_at = np.zeros(0)  # s, simulation time of the last lane change seen (−inf: none)
        self.decided_at = np.zeros(0)  # s, simulation time of the last learned lane-change decision (−inf: none)
        self.has_prev = np.zeros(0, dtype=bool)
        self.segment = np.zeros(0, dtype=np.int64)

    def add(self, new: list[dict]) -> None:
        """Append the vehicles that departed in one step, each a dict of ``vid``, ``learned``,
        ``driver``, ``min_gap``, ``speed_factor``, ``decel``, ``accel``, ``record``, ``key`` and ``vclass``: one
        concatenation per array and step rather than per vehicle (a thousand vehicles can
        depart in the first step)."""
        if not new:
            return
        m = len(new)
        self.ids.extend(v["vid"] for v in new)
        column = lambda name, a: np.concatenate([a, np.array([v[name] for v in new], dtype=a.dtype)])  # noqa: E731
        for name in ("learned", "driver", "min_gap", "speed_factor", "decel", "accel", "record", "key", "vclass"):
            setattr(self, name, column(name, getattr(self, name)))
        grow = lambda a, value: np.concatenate([a, np.full((m, *a.shape[1:]), value, dtype=a.dtype)])  # noqa: E731
        self.fresh = grow(self.fresh, True)
        self.commanded = grow(self.commanded, np.nan)
        self.last_speed = grow(self.last_speed, np.nan)
        self.has_prev = grow(self.has_prev, False)
        self.segment = grow(self.segment, 0)
        self.prev_lane = grow(self.prev_lane, 0)
        self.last_lane = grow(self.last_lane, -1)
        self.last_edge = grow(self.last_edge, -1)
        self.changed_at = grow(self.changed_at, -np.inf)
        self.decided_at = grow(self.decided_at, -np.inf)
        self.hist = {k: grow(v, 0.0) for k, v in self.hist.items()}
        self.prev = {k: grow(v, np.nan) for k, v in self.prev.items()}

    def keep(self, mask: np.ndarray) -> None:
        self.ids = list(compress(self.ids, mask))
        for name in ("learned", "driver", "min_gap", "speed_factor", "decel", "accel", "last_speed", "record", "fresh", "commanded", "key",
                     "has_prev", "segment", "prev_lane", "vclass", "last_lane", "last_edge", "changed_at",
                     "decided_at"):
            setattr(self, name, getattr(self, name)[mask])
        self.hist = {k: v[mask] for k, v in self.hist.items()}
        self.prev = {k: v[mask] for k, v in self.prev.items()}


def check_inputs(model, config, assignment: Assignment, *, record: str, record_every: int, reference_speed: float | None = None,
                 desired_speed: str = DEFAULT_MODE) -> dict:
    """Every check of a run, before anything starts or is written; returns the resolved rules."""
    from driverstyle.sim.network import config_vtypes

    if abs(float(model.dt) - config.step_length) > 1e-9:
        raise ScenarioError(f"{config.path}: step-length {config.step_length:g} s, but the model was trained at dt = {model.dt:g} s; "
                            "use a config with the model's step or a model trained at this step")
    if record not in RECORD_CHOICES:
        raise DriverstyleError(f"record={record!r}; valid: {', '.join(RECORD_CHOICES)}")
    if isinstance(record_every, bool) or not isinstance(record_every, int) or record_every < 1:
        raise DriverstyleError(f"record_every={record_every!r} must be a whole number of steps ≥ 1")
    transfer_rule(model, desired_speed, reference_speed)
    known, distributions = config_vtypes(config)
    for name in assignment.vtypes:
        if name in distributions:
            raise AssignmentError(f"assignment names {name!r}, a vTypeDistribution of {config.path}: a rule matches a vehicle's "
                                  "own vType, so name the distribution's member types")
        if name not in known:
            shown = ", ".join(sorted(known - {"DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE", "DEFAULT_CONTAINERTYPE", "DEFAULT_TAXITYPE", "DEFAULT_RAILTYPE"}))
            raise AssignmentError(f"assignment names vType {name!r}, which {config.path} does not define; its vTypes: {shown}")
    resolved = {name: rule.resolve(model) for name, rule in assignment.vtypes.items()}
    if assignment.default is not None:
        resolved[None] = assignment.default.resolve(model)
    return resolved


def simulate(
    scenario,
    model,
    out: str | os.PathLike,
    *,
    assignment: Assignment | None = None,
    record: str = "learned",
    record_every: int = 1,
    seed: int = 0,
    end: float | None = None,
    reference_speed: float | None = None,
    desired_speed: str = DEFAULT_MODE,
    sumo_safety: bool = True,
    cooperate: bool = True,
    lane_changes: bool = True,
    model_path: str | None = None,
    progress: bool = True,
) -> dict:
    """Run ``scenario`` (a ``.sumocfg`` path or built-in name) with the assigned vehicles driven
    by ``model``; write ``out/run.json``, ``out/trajectories.parquet`` (unless ``record="none"``)
    and the outputs the config asks SUMO for. Returns run.json's content.

    ``sumo_safety=False`` drops SUMO's safe speed from the learned vehicles' speed mode: their
    collisions are then the policy's own, and traffic lights and right of way are not kept (for
    roads without junctions). ``desired_speed`` and ``reference_speed`` (m/s; default the model's)
    choose the speed-limit transfer (module docstring). ``cooperate=False`` leaves out
    :func:`lane_change_yield` (learned vehicles then ignore SUMO's lane-change speed wishes, as
    before it existed: for comparisons only). With ``lane_changes`` a model with the lane-change
    head decides its vehicles' discretionary lane changes (:func:`learned_lane_changes`); False
    leaves them to SUMO's LC2013, as for a model without the head. Everything is checked before anything starts; the outputs are built in a temporary folder
    beside ``out`` and moved in at the end, so a failed run leaves nothing behind.
    """

    config = resolve_scenario(scenario)
    assignment = assignment if assignment is not None else assignment_from_flags()
    resolved = check_inputs(model, config, assignment, record=record, record_every=record_every, reference_speed=reference_speed,
                            desired_speed=desired_speed)
    rule = transfer_rule(model, desired_speed, reference_speed)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DriverstyleError(f"{out}: exists and is not a folder")
    if not out.parent.is_dir():
        raise DriverstyleError(f"{out}: folder {out.parent} does not exist")
    if end is not None and not (isinstance(end, (int, float)) and math.isfinite(end) and end > config.begin):
        raise DriverstyleError(f"end={end!r} must be a time in s after the config's begin ({config.begin:g} s)")

    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        info = _run(config, model, work, assignment, resolved, record=record, record_every=record_every, seed=seed,
                    end=end, reference_speed=rule.reference_speed if rule.relative else None, sumo_safety=sumo_safety,
                    cooperate=cooperate, lane_changes=lane_changes, progress=progress)
        info.update(model=model_path, scenario=str(config.path), desired_speed=rule.mode, reference_speed=rule.reference_speed)
        (work / "driverstyle-envelope.add.xml").unlink(missing_ok=True)
        atomic_write(work / "run.json", lambda tmp: tmp.write_text(json.dumps(info, indent=2)))
        out.mkdir(exist_ok=True)
        for f in sorted(work.iterdir(), key=lambda p: p.name == "run.json"):  # run.json last: the completion mark
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return info


def _run(config, model, work: Path, assignment: Assignment, resolved: dict, *, record: str, record_every: int, seed: int,
         end: float | None, reference_speed: float | None, sumo_safety: bool, progress: bool, cooperate: bool = True,
         lane_changes: bool = True) -> dict:
    tracked = _Tracked(int(model.config.history))
    stream = TrajectoryStream(work / "trajectories.parquet") if record != "none" else None
    # The forward runs on one thread (MeanPolicy sees to it: several spin-wait for each other).
    return _loop(config, model, work, assignment, resolved, tracked=tracked, stream=stream, record=record,
                 record_every=record_every, seed=seed, end=end, reference_speed=reference_speed,
                 sumo_safety=sumo_safety, cooperate=cooperate, lane_changes=lane_changes, progress=progress)


def _loop(config, model, work, assignment, resolved, *, tracked, stream, record, record_every, seed, end, reference_speed,
          sumo_safety, progress, cooperate=True, lane_changes=True) -> dict:
    from driverstyle.sim.network import NetworkSim

    history = tracked.history
    learned_by_style: dict[str, int] = {}
    learned_total = 0
    dt = config.step_length
    every_dt = record_every * dt
    policy = MeanPolicy(model)  # the forward of act, its per-driver parts computed once
    # The learned lane changes' draws: one stream for the run, in the tracked vehicles' order.
    lane_rng = np.random.default_rng([int(seed) % 2**63, _LANE_STREAM]) if lane_changes and getattr(model, "has_lane_head", False) else None
    lane_log = _LaneLog(len(model.driver_ids))
    with NetworkSim(config, work, seed=seed, end=end, sumo_safety=sumo_safety) as sim:
        stop = sim.end
        bar = tqdm(total=None if stop is None else round(stop - config.begin, 6), desc="simulate", unit="sim s",
                   disable=None if progress else True)
        t0 = time.perf_counter()
        steps = 0
        interventions, shortfall = 0, 0.0  # vehicle-steps SUMO's safe speed lowered; Σ m/s it took off
        over_limit = controlled_steps = 0  # learned vehicle-steps above the lane's limit × speed factor; all
        yields = 0  # learned vehicle-steps slowed for SUMO's lane-change model (lane_change_yield)
        assertive = 0  # learned vehicle-steps changing lanes urgently at SUMO's own assertiveness (assert_urgent_changes)
        spent = dict.fromkeys(("sumo_step", "read", "policy", "apply"), 0.0)  # s of the loop in each part
        while sim.running():
            clock = time.perf_counter()
            departed, arrived = sim.step()
            spent["sumo_step"] += time.perf_counter() - clock
            steps += 1
            t = sim.time
            departing = []
            for vid in departed:
                type_id = sim.vehicle_type(vid)
                rule_key = type_id if type_id in assignment.vtypes else None
                rule = assignment.rule_for(type_id)
                learned, driver = False, -1
                if rule is not None:
                    rng = _vehicle_draw(seed, vid)
                    if rng.random() < rule.share:
                        index, p = resolved[rule_key]
                        driver = int(index[rng.choice(len(index), p=p)])
                        learned = True
                rec = record == "all" or (record == "learned" and learned)
                sim.subscribe(vid, type_id, odometer=rec)
                if not (learned or rec):
                    continue
                min_gap = sim.type_value(type_id, "MinGap")
                speed_factor = sim.speed_factor(vid)
                if learned:
                    sim.take_control(vid, type_id, learned_lane_changes=lane_rng is not None)
                    learned_total += 1
                    style = model.driver_styles.get(model.driver_ids[driver]) or ""
                    learned_by_style[style] = learned_by_style.get(style, 0) + 1
                key = -1
                if stream is not None and rec:
                    key = len(stream.names)
                    who = model.driver_ids[driver] if learned else f"sumo:{vid}"
                    style = (model.driver_styles.get(who) or "") if learned else ""
                    stream.names.append((who, vid, style, vid, type_id, learned))
                departing.append(dict(vid=vid, learned=learned, driver=driver, min_gap=min_gap, speed_factor=speed_factor,
                                      vclass=sim.vehicle_class(type_id),
                                      decel=sim.type_value(type_id, "Decel"), accel=sim.type_value(type_id, "Accel"), record=rec, key=key))
            tracked.add(departing)
            if arrived and tracked.ids:
                gone = np.fromiter(map(arrived.__contains__, tracked.ids), bool, len(tracked.ids))
                if gone.any():
                    tracked.keep(~gone)
            clock = time.perf_counter()
            sim.read()
            spent["read"] += time.perf_counter() - clock
            if tracked.ids:
                state = sim.state(tracked.ids, tracked.min_gap, odometer=stream is not None)
                # A teleporting vehicle keeps its place, but starts a new episode when it is back.
                gone = ~state.present
                tracked.fresh |= gone
                tracked.has_prev &= ~gone
                _update_history(tracked, state)
                commanded = tracked.commanded  # the speeds set for the step just done (NaN: none)
                with np.errstate(invalid="ignore"):
                    lowered = state.speed < commanded - _INTERVENTION_TOLERANCE
                interventions += int(np.count_nonzero(lowered))
                shortfall += float(np.sum(commanded[lowered] - state.speed[lowered]))
                tracked.commanded = np.full(len(commanded), np.nan)
                last_speed, tracked.last_speed = tracked.last_speed, state.speed  # (NaN while teleporting)
                control = tracked.learned & state.present
                if control.any():
                    rows = np.flatnonzero(control)
                    controlled_ids = tracked.ids if len(rows) == len(tracked.ids) else list(compress(tracked.ids, control))
                    k = transfer_scale(state.allowed_speed[rows], reference_speed)
                    if history:
                        feats = policy_features(tracked.hist["speed"][rows], tracked.hist["gap"][rows], tracked.hist["leader"][rows], k)
                    else:
                        feats = policy_features(state.speed[rows], state.gap[rows], state.leader_speed[rows], k)
                    cap = state.allowed_speed[rows] * tracked.speed_factor[rows]
                    clock = time.perf_counter()
                    accel = policy(feats, tracked.driver[rows])
                    spent["policy"] += time.perf_counter() - clock
                    target = next_speed(state.speed[rows], accel, k, cap, tracked.decel[rows], dt, comfortable=sumo_safety)
                    if cooperate:
                        target, yielding = lane_change_yield(target, state.speed[rows], state.sumo_speed[rows], commanded[rows],
                                                             last_speed[rows] + tracked.accel[rows] * dt, tracked.decel[rows], dt)
                        yields += int(np.count_nonzero(yielding))
                        assertive += sim.assert_urgent_changes(controlled_ids, state.row[rows])
                    clock = time.perf_counter()
                    sim.command(controlled_ids, target)
                    spent["apply"] += time.perf_counter() - clock
                    tracked.commanded[rows] = target
                    lane_log.moved(tracked, state, rows, dt, t)
                    if lane_rng is not None:
                        asked = learned_lane_changes(model, sim, tracked, state, rows, feats, k, lane_rng)
                        lane_log.asked(tracked.driver[rows], asked)
                    over_limit += int(np.count_nonzero(state.speed[rows] > cap + _INTERVENTION_TOLERANCE))
                    controlled_steps += len(rows)
                if stream is not None and steps % record_every == 0:
                    _record(stream, tracked, state, t, every_dt)
            if steps % 10 == 0:
                bar.update(round(10 * dt, 6))
        wall = time.perf_counter() - t0
        bar.update(max(0.0, round(steps * dt - bar.n, 6)))
        bar.close()
        rows = stream.close() if stream is not None else 0
        versions = _versions()
        info = {
            "seed": seed,
            "sumo_seed": int(seed) % 2**31,
            "record": record,
            "record_every": record_every,
            "assignment": assignment.to_json(),
            "reference_speed": reference_speed,
            "sumo_safety": sumo_safety,
            "cooperate": cooperate,
            "step_length": dt,
            "begin": config.begin,
            "end": sim.time,
            "steps": steps,
            "inserted": sim.inserted,
            "arrived": sim.arrived,
            "learned": learned_total,
            "learned_by_style": learned_by_style,
            "collisions": sim.collisions,
            "colliding_vehicles": sim.colliding_vehicles,
            "teleports": sim.teleports,
            "learned_vehicle_steps": controlled_steps,
            "over_limit_steps": over_limit,
            "envelope_interventions": interventions,
            "envelope_mean_shortfall": shortfall / interventions if interventions else 0.0,
            "lane_change_yield_steps": yields,
            "urgent_lane_change_steps": assertive,
            # Whose lane changes: the model's head (learned), or SUMO's LC2013 for learned vehicles too.
            "learned_lane_changes": lane_rng is not None,
            "lane_changes_by_style": lane_log.by_style(model),
            "running_max": sim.running_max,
            "vehicle_updates": sim.vehicle_updates,
            "wall_seconds": wall,
            "vehicle_updates_per_second": sim.vehicle_updates / wall if wall > 0 else None,
            # Where the loop's time went: SUMO's step (with its subscriptions), the batch read,
            # the policy's forward, setting the speeds; the rest is driverstyle's own bookkeeping.
            "seconds": {**{k: round(v, 3) for k, v in spent.items()}, "other": round(wall - sum(spent.values()), 3)},
            "trajectory_rows": rows,
            "outputs": sorted(Path(v).name for v in config.outputs.values()),
            "versions": versions,
        }
    info["emergency_braking_warnings"] = sim.emergency_braking_warnings()  # SUMO writes its log out on close
    return info


def _update_history(tracked: _Tracked, state) -> None:
    """Shift the observation histories by one step; a fresh vehicle's first row stands in for
    the rows before it appeared (as in training)."""
    current = {"speed": state.speed, "gap": state.gap, "leader": state.leader_speed}
    fresh = tracked.fresh & state.present
    for name, hist in tracked.hist.items():
        if hist.shape[1] > 1:
            hist[:, 1:] = hist[:, :-1]
        hist[:, 0] = current[name]
        hist[fresh] = current[name][fresh, None]
    tracked.fresh &= ~state.present


def _record(stream: TrajectoryStream, tracked: _Tracked, state, t: float, every_dt: float) -> None:
    """Write each recorded vehicle's previous sample, now that its accel is known, and keep this one."""
    rec = tracked.record & state.present
    emit = rec & tracked.has_prev
    if emit.any():
        i = np.flatnonzero(emit)
        accel = (state.speed[i] - tracked.prev["speed"][i]) / every_dt
        stream.add(tracked.key[i], t=tracked.prev["t"][i], position=tracked.prev["position"][i], lane=tracked.prev_lane[i],
                   speed=tracked.prev["speed"][i], accel=accel, gap=tracked.prev["gap"][i], leader_speed=tracked.prev["leader_speed"][i])
    # A vehicle back from a teleport starts a new episode: a new key with the next segment's name.
    restart = rec & ~tracked.has_prev & (tracked.segment > 0)
    for i in np.flatnonzero(restart):
        who, vid, style, vehicle, vtype, learned = stream.names[tracked.key[i]]
        tracked.key[i] = len(stream.names)
        stream.names.append((who, f"{vid}#{tracked.segment[i]}", style, vehicle, vtype, learned))
    tracked.segment[rec & ~tracked.has_prev] += 1
    tracked.prev["t"][rec] = t
    tracked.prev["position"][rec] = state.distance[rec]
    tracked.prev["speed"][rec] = state.speed[rec]
    tracked.prev["gap"][rec] = state.gap[rec]
    tracked.prev["leader_speed"][rec] = state.leader_speed[rec]
    tracked.prev_lane[rec] = state.lane[rec]
    tracked.has_prev |= rec


def _versions() -> dict:
    import libsumo
    import pyarrow
    import torch

    try:
        sumo_version = libsumo.getVersion()[1]  # while the simulation runs
    except Exception:  # noqa: BLE001 - the version is informative only
        sumo_version = "unknown"
    return {"driverstyle": __version__, "sumo": sumo_version, "python": platform.python_version(),
            "numpy": np.__version__, "pyarrow": pyarrow.__version__, "torch": torch.__version__}


# --------------------------------------------------------------------------------------------
# The batch job
# --------------------------------------------------------------------------------------------

#: run.json figures that a batch run's metrics.json (and so summary.parquet) carries.
BATCH_METRICS = ("inserted", "arrived", "learned", "collisions", "teleports", "emergency_braking_warnings",
                 "envelope_interventions", "vehicle_updates_per_second", "trajectory_rows")


def batch_params(params: dict, base: Path) -> dict:
    """A simulate run's parameters with its files (scenario, assignment) resolved against the
    grid file's folder ``base``, checked like ``driverstyle simulate`` checks them."""
    from driverstyle.learn.model import load

    params = dict(params)
    for key in ("scenario", "assignment"):
        value = params.get(key)
        if isinstance(value, str) and value not in builtin_sumocfgs() and not Path(value).is_absolute():
            params[key] = str((base / value).resolve())
    if "assignment" in params and ("share" in params or "drivers" in params):
        raise DriverstyleError("a simulate run takes an assignment file or share/drivers, not both")
    config = resolve_scenario(params["scenario"])
    check_inputs(load(params["model"]), config, _batch_assignment(params), record=params.get("record", "learned"),
                 record_every=params.get("record_every", 1), reference_speed=params.get("reference_speed"),
                 desired_speed=params.get("desired_speed", DEFAULT_MODE))
    return params


def _batch_assignment(params: dict) -> Assignment:
    if "assignment" in params:
        return load_assignment(params["assignment"])
    return assignment_from_flags(share=params.get("share"), drivers=params.get("drivers"))


def batch_run(params: dict, folder: Path) -> None:
    """One simulate run of a batch into ``folder``: the outputs of ``simulate``, then
    ``metrics.json`` (the run's completion mark)."""
    from driverstyle.learn.model import load

    t0 = time.perf_counter()
    info = simulate(params["scenario"], load(params["model"]), folder, assignment=_batch_assignment(params),
                    record=params.get("record", "learned"), record_every=params.get("record_every", 1), seed=params.get("seed", 0),
                    end=params.get("end"), reference_speed=params.get("reference_speed"), desired_speed=params.get("desired_speed", DEFAULT_MODE),
                    sumo_safety=params.get("safety", "sumo") == "sumo", model_path=params["model"], progress=False)
    metrics = {k: info[k] for k in BATCH_METRICS}
    metrics["run_seconds"] = time.perf_counter() - t0
    atomic_write(folder / "metrics.json", lambda tmp: tmp.write_text(json.dumps(metrics)))
