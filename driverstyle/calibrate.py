"""``calibrate``: IDM parameters per driver by leader replay, written as SUMO vehicle types.

For each driver, SciPy's differential evolution minimises the spacing RMSE of its leader-replay
segments (:mod:`driverstyle.replay`). The optimiser evaluates a whole population per step on a
vectorised in-process replay that uses SUMO's IDM update (:func:`driverstyle.idm.sumo_idm_next_speed`,
tested against SUMO), and the final parameters are replayed in SUMO itself, whose errors are the
ones reported. Drivers are fitted and checked in parallel processes, or on Ray
(:mod:`driverstyle.parallel`), and each driver's result can be kept as it finishes (resume).

Bounds (SI units) are wide enough for highway and congested-arterial drivers alike, see
:data:`BOUNDS`; δ stays 4 unless asked (it trades off against a and v0 and is poorly identified).

A table with the lane-change columns also gets each driver's LC2013 parameters (``lcSpeedGain,
lcCooperative, lcAssertive, lcKeepRight``), fitted in the same per-driver task after the IDM fit
by running SUMO on a probe road like the ``lane_changing`` scenario
(:mod:`driverstyle.lane_calibrate`), and written into the vTypes (``laneChangeModel="LC2013"``)
and ``profiles.json``; other tables give the profiles they always did, byte for byte.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import re
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd
from scipy.optimize import differential_evolution

from driverstyle.desired_speed import DEFAULT_MODE, DesiredSpeed, desired_speed_rule, driver_reference_speeds
from driverstyle.idm import sumo_idm_next_speed
from driverstyle.parallel import RETRIES, map_keys
from driverstyle.replay import replay_metrics, replay_stretches
from driverstyle.segments import COLLISION_SPACING_ERROR, Segment, replay_segments
from driverstyle.sim.sumo import idm_vtype_attributes
from driverstyle.table import atomic_write, validate_table
from driverstyle.types import DriversFailedError, DriverstyleError, IDMParams, one_line

#: Search bounds: name → (low, high).
BOUNDS: dict[str, tuple[float, float]] = {
    "accel": (0.1, 5.0),  # a, m/s²
    "decel": (0.1, 6.0),  # b, m/s²
    "tau": (0.1, 4.0),  # T, s
    "min_gap": (0.1, 10.0),  # s0, m
    "desired_speed": (1.0, 45.0),  # v0, m/s
    "delta": (1.0, 8.0),  # δ, only with fit_delta
}
FITTED = ("accel", "decel", "tau", "min_gap", "desired_speed")


@dataclass(frozen=True)
class Profile:
    """One driver's calibrated IDM and its leader-replay errors in SUMO."""

    driver_id: str
    style: str | None
    accel: float
    decel: float
    tau: float
    min_gap: float
    desired_speed: float
    delta: float
    spacing_rmse: float  # m, in SUMO
    spacing_nrmse: float
    fit_rmse: float  # m, the optimiser's own (in-process) figure
    segments: int
    replay_steps: int = 0  # simulated steps the optimiser spent: candidates evaluated × steps replayed
    reference_speed: float | None = None  # m/s, V_ref: the limit of the road the driver was recorded on (None: unknown)
    lane_change: dict | None = None  # LC2013 parameters (lcSpeedGain, lcCooperative, lcAssertive, lcKeepRight); None: not fitted
    lane_change_fit: dict | None = None  # the fit's recorded and simulated figures (driverstyle.lane_calibrate)

    @property
    def idm(self) -> IDMParams:
        return IDMParams(self.accel, self.decel, self.tau, self.min_gap, self.desired_speed, self.delta)

    def desired_speed_rule(self, mode: str = DEFAULT_MODE, reference_speed: float | None = None) -> DesiredSpeed:
        """The export's rule for this driver (:mod:`driverstyle.desired_speed`): V_ref =
        ``reference_speed`` if given, else the driver's own."""
        return desired_speed_rule(mode, given=reference_speed, recorded=self.reference_speed, what=f"profile {self.driver_id!r}")


class _Batch:
    """A driver's segments padded into arrays, to replay many parameter sets at once.

    The segments are held longest first, and each step replays only those still running (a
    prefix): a driver with one long stretch and many short ones costs its rows, not its number
    of stretches × its longest (the padding that made long recordings ~2.5× slower per row)."""

    def __init__(self, segments: list[Segment]) -> None:
        self.dt = segments[0].dt
        segments = sorted(segments, key=lambda s: -len(s.gap))  # stable: equal lengths keep their order
        n = len(segments[0].gap)
        self.valid = np.zeros((len(segments), n), dtype=bool)
        self.obs_gap = np.zeros((len(segments), n))
        self.leader_speed = np.zeros((len(segments), n))
        self.speed0 = np.array([s.speed[0] for s in segments])
        for i, s in enumerate(segments):
            m = len(s.gap)
            # Rows 1 … m−1 are scored (row 0 is the given initial state), as in SUMO's replay.
            self.valid[i, 1:m] = True
            self.obs_gap[i, :m] = s.gap
            self.leader_speed[i, :m] = s.leader_speed
            self.leader_speed[i, m:] = s.leader_speed[-1]
        self.n_valid = self.valid.sum()
        # Segments still running at step k (its result, row k + 1, is scored): a prefix.
        self.running = self.valid[:, 1:].sum(axis=0)

    def rmse(self, params: np.ndarray) -> np.ndarray:
        """Spacing RMSE (m) of each column of ``params`` (6 × P: a, b, T, s0, v0, δ)."""
        p = {name: params[i][:, None] for i, name in enumerate(("accel", "decel", "tau", "min_gap", "desired_speed", "delta"))}
        n_pop, (n_seg, n_steps) = params.shape[1], self.valid.shape
        speed = np.broadcast_to(self.speed0, (n_pop, n_seg)).copy()
        gap = np.broadcast_to(self.obs_gap[:, 0], (n_pop, n_seg)).copy()
        sq = np.zeros(n_pop)
        collided = np.zeros((n_pop, n_seg), dtype=bool)
        width = n_seg
        for k in range(n_steps - 1):
            if self.running[k] < width:  # the shortest running segments ended: drop them
                width = int(self.running[k])
                speed, gap, collided = speed[:, :width], gap[:, :width], collided[:, :width]
            lead, lead_next = self.leader_speed[:width, k], self.leader_speed[:width, k + 1]
            speed = sumo_idm_next_speed(speed, gap, lead, dt=self.dt, **p)
            # SUMO's Euler update: both vehicles move by their new speeds.
            gap = gap + (lead_next - speed) * self.dt
            # The collision rule of driverstyle.segments: from the first overlap on, each row
            # counts COLLISION_SPACING_ERROR (the follower keeps driving, but is no longer scored).
            collided |= gap < 0
            err = np.where(collided, COLLISION_SPACING_ERROR**2, (gap - self.obs_gap[:width, k + 1]) ** 2)
            sq += err.sum(axis=1)
        return np.sqrt(sq / self.n_valid)


def _fit(job: tuple) -> tuple[str, np.ndarray, float, int]:
    driver_id, segments, fit_delta, seed, maxiter, popsize = job
    batch = _Batch(segments)
    names = FITTED + (("delta",) if fit_delta else ())
    bounds = [BOUNDS[n] for n in names]

    evaluated = 0  # candidates replayed (SciPy's nfev counts calls when vectorised)

    def objective(x: np.ndarray) -> np.ndarray:
        nonlocal evaluated
        x = np.atleast_2d(x.T).T  # (n_params, P)
        evaluated += x.shape[1]
        full = np.vstack([x, np.full((1, x.shape[1]), 4.0)]) if not fit_delta else x
        return batch.rmse(full)

    result = differential_evolution(
        objective, bounds, vectorized=True, updating="deferred", seed=seed, maxiter=maxiter,
        popsize=popsize, tol=1e-6, polish=False,
    )
    best = np.r_[result.x, 4.0] if not fit_delta else result.x
    return driver_id, best, float(result.fun), evaluated * int(batch.n_valid)


#: Bump when a change alters what a stored fit would be: older stored fits are then refitted.
STORE_VERSION = 1
POOLED = "pooled"  # the key of the one fit of ``pooled``


def store_path(out: str | Path) -> Path:
    """The resumable store of a calibration written to ``out`` (profiles.xml): the folder
    ``profiles.calibration/`` beside it, one JSON per driver."""
    out = Path(out)
    return out.with_name(out.stem + ".calibration")


class _Store:
    """Each driver's fit, then its SUMO check, as they finish: one JSON file per driver, written
    atomically. An entry counts only for the same segments (their digest) and settings."""

    def __init__(self, folder: Path | None, settings: dict) -> None:
        self.folder, self.settings = folder, settings
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)

    def _file(self, key: str) -> Path:
        name = "__pooled__" if key == POOLED else _sumo_id(key)[:60]
        return self.folder / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:12]}.json"

    def get(self, key: str, digest: str) -> dict | None:
        if self.folder is None or not self._file(key).is_file():
            return None
        try:
            entry = json.loads(self._file(key).read_text())
        except (OSError, ValueError):
            return None  # unreadable: fitted again
        same = entry.get("key") == key and entry.get("digest") == digest and entry.get("settings") == self.settings
        return entry if same else None

    def put(self, key: str, digest: str, **values) -> None:
        if self.folder is not None:
            entry = {"key": key, "digest": digest, "settings": self.settings, **values}
            atomic_write(self._file(key), lambda tmp: tmp.write_text(json.dumps(entry)))


def _digest(segments: list[Segment]) -> str:
    """SHA-256 of the stretches a fit is made on (their ids, steps and recorded values)."""
    h = hashlib.sha256()
    for s in segments:
        h.update(f"{s.driver_id}|{s.key}|{s.dt!r}|{len(s.gap)}".encode())
        for a in (s.speed, s.gap, s.leader_speed):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class _Shared:
    """What every driver's task reads: its segments, the settings, the fits already made."""

    segments: dict[str, list[Segment]]  # driver → its stretches
    fit_delta: bool
    seed: int
    maxiter: int
    popsize: int
    fits: dict[str, tuple]  # driver → (params, fit_rmse, replay_steps) already made (stored, or pooled)
    references: dict[str, float | None]  # driver → V_ref (m/s), the grid its v0 is snapped to; None: not snapped
    lane_targets: dict | None = None  # driver → LaneChangeTargets, for tables with lane changes; None: no LC2013 fit
    probe_road: object = None  # the ProbeRoad the LC2013 fit runs on (with lane_targets)


def _check(driver: str, segments: list[Segment], params: IDMParams) -> tuple[float, float]:
    """The driver's leader replay in SUMO with ``params``: spacing RMSE (m) and NRMSE."""
    checked = replay_metrics(replay_stretches(segments, idm={driver: params}, progress=False))
    return float(checked.loc[driver, "spacing_rmse"]), float(checked.loc[driver, "spacing_nrmse"])


def _calibrate_driver(shared: _Shared, driver: str) -> dict:
    """One driver: its fit (unless made already), then its check in SUMO. A failed check keeps the
    fit (retried in here; its error returned) so that the fit is stored all the same."""
    segments = shared.segments[driver]
    if driver in shared.fits:
        best, fit_rmse, steps = shared.fits[driver]
    else:
        _, best, fit_rmse, steps = _fit((driver, segments, shared.fit_delta, shared.seed, shared.maxiter, shared.popsize))
    snapped = _on_speed_factor_grid(IDMParams(*best), shared.references[driver])
    best = (snapped.accel, snapped.decel, snapped.tau, snapped.min_gap, snapped.desired_speed, snapped.delta)
    fit = {"params": [float(v) for v in best], "fit_rmse": float(fit_rmse), "replay_steps": int(steps)}
    for attempt in range(RETRIES + 1):
        try:
            check = _check(driver, segments, IDMParams(*fit["params"]))
            break
        except Exception as exc:  # noqa: BLE001 - the driver's failure, named; the others go on
            error = f"its SUMO check failed: {one_line(exc)}"
    else:
        return {"fit": fit, "check": None, "error": error}
    if shared.lane_targets is None:
        return {"fit": fit, "check": check, "error": None}
    for attempt in range(RETRIES + 1):
        try:
            return {"fit": fit, "check": check, "lane_change": _fit_lane_change(shared, driver, IDMParams(*fit["params"])), "error": None}
        except Exception as exc:  # noqa: BLE001 - as above
            error = f"its LC2013 fit failed: {one_line(exc)}"
    return {"fit": fit, "check": check, "error": error}


def _fit_lane_change(shared: _Shared, driver: str, idm: IDMParams) -> dict:
    """The driver's LC2013 fit (:func:`driverstyle.lane_calibrate.fit_lane_changes`), its probes
    driving its calibrated IDM with its own v0 (m/s) on the probe road."""
    from driverstyle.lane_calibrate import fit_lane_changes
    from driverstyle.sim.lc2013 import lc2013_attributes

    def vtype_for(params: dict, type_id: str) -> str:
        return f"<vType id={quoteattr(type_id)} {idm_vtype_attributes(idm)} {lc2013_attributes(params)}/>"

    seed = shared.seed + int(hashlib.sha256(driver.encode()).hexdigest()[:6], 16)  # each driver its own traffic
    return fit_lane_changes(shared.lane_targets[driver], vtype_for, road=shared.probe_road, seed=seed)


def _fit_pooled(shared: _Shared, key: str) -> dict:
    everything = [s for segs in shared.segments.values() for s in segs]
    _, best, fit_rmse, steps = _fit((key, everything, shared.fit_delta, shared.seed, shared.maxiter, shared.popsize))
    return {"params": [float(v) for v in best], "fit_rmse": float(fit_rmse), "replay_steps": int(steps)}


def calibrate(
    table: pd.DataFrame,
    *,
    pooled: bool = False,
    fit_delta: bool = False,
    workers: int | None = None,
    seed: int = 0,
    maxiter: int = 60,
    popsize: int = 12,
    progress: bool = True,
    ray: str | None = None,
    store: str | Path | None = None,
    desired_speed: str = DEFAULT_MODE,
    reference_speed: float | None = None,
) -> list[Profile]:
    """Fit IDM per driver of ``table`` (or one set for all with ``pooled``); check it in SUMO.

    Drivers run on ``workers`` local processes (default: all cores), or on Ray with ``ray``
    (``"local"``, ``"auto"`` or a cluster address, :mod:`driverstyle.parallel`); the results are
    the same either way. With ``store`` (a folder, :func:`store_path`), each driver's fit and check
    are kept there as they finish, and a rerun with the same table and settings takes them from it
    (resume). A driver that fails (after a retry) is named in a
    :class:`~driverstyle.types.DriversFailedError` carrying every other driver's profile.

    Each profile keeps V_ref (m/s), the speed limit of the road its driver was recorded on:
    ``reference_speed`` if given, else the table's ``reference_speed`` column. With
    ``desired_speed="relative"`` (the default: profiles exported relative to the limit, see
    :mod:`driverstyle.desired_speed`) a driver without one is refused before any fitting. Where
    V_ref is known, v0 is snapped to the grid SUMO's speed factors allow (``round(v0/V_ref, 4) ×
    V_ref``, at most 0.00005·V_ref away) before the SUMO check, so that the exported vType, relative
    or absolute, drives exactly the v0 whose errors are reported."""
    table = validate_table(table, "the table given to calibrate()")  # the CLI's checks, for Python callers too
    references = driver_reference_speeds(table, "the table given to calibrate()")
    rules = {d: desired_speed_rule(desired_speed, given=reference_speed, recorded=v, what=f"driver {d!r} of the table")
             for d, v in sorted(references.items())}
    segments = replay_segments(table)
    if not segments:
        raise DriverstyleError("the table has no episode that follows one leader for 5 s or more; calibration needs leaders")
    by_driver: dict[str, list[Segment]] = {}
    for s in segments:
        by_driver.setdefault(s.driver_id, []).append(s)
    drivers = sorted(by_driver)
    workers = max(1, min(workers or multiprocessing.cpu_count(), len(drivers)))
    settings = {"version": STORE_VERSION, "pooled": pooled, "fit_delta": fit_delta, "seed": seed, "maxiter": maxiter, "popsize": popsize}
    lane_targets, probe_road = _lane_change_setup(table)
    lane_key = None
    if lane_targets is not None:
        from driverstyle.lane_calibrate import fit_settings

        # Entries of a table with lane changes also hold its LC2013 fit (only then: stored fits of
        # other tables stay valid). That fit has its own key: a new LC2013 search refits it alone.
        settings["lane_change_fit"] = 1
        lane_key = fit_settings(probe_road)
    kept = _Store(Path(store) if store is not None else None, settings)
    shared = _Shared(segments=by_driver, fit_delta=fit_delta, seed=seed, maxiter=maxiter, popsize=popsize, fits={},
                     references={d: rules[d].reference_speed for d in drivers}, lane_targets=lane_targets, probe_road=probe_road)

    if pooled:
        digest_all = _digest(segments)
        entry = kept.get(POOLED, digest_all)
        if entry is None:
            fits, errors = map_keys(_fit_pooled, [POOLED], shared=shared, workers=1, desc="calibrate (pooled fit)", progress=progress)
            if errors:
                raise DriverstyleError(f"the pooled fit failed: {errors[POOLED]}")
            entry = fits[POOLED]
            kept.put(POOLED, digest_all, **entry)
        pooled_fit = (np.array(entry["params"]), entry["fit_rmse"], entry["replay_steps"])
        digests = {d: digest_all for d in drivers}
    else:
        digests = {d: _digest(by_driver[d]) for d in drivers}
    # A driver's V_ref decides the grid its v0 is snapped to before the check: part of what is kept.
    digests = {d: f"{digests[d]}|{rules[d].reference_speed!r}" for d in drivers}
    if lane_targets is not None:  # the recorded lane changes are what the LC2013 fit is made on
        digests = {d: f"{digests[d]}|{lane_targets[d]!r}" for d in drivers}

    done: dict[str, dict] = {}
    todo = []
    for d in drivers:
        entry = kept.get(d, digests[d])
        if entry is not None and entry.get("check") is not None and (
                lane_targets is None or (entry.get("lane_change") or {}).get("key") == lane_key):
            done[d] = entry
            continue
        if pooled:
            shared.fits[d] = pooled_fit
        elif entry is not None:  # fitted, not yet checked
            shared.fits[d] = (np.array(entry["fit"]["params"]), entry["fit"]["fit_rmse"], entry["fit"]["replay_steps"])
        todo.append(d)

    def store_result(d: str, result: dict) -> None:
        extra = {"lane_change": {**result["lane_change"], "key": lane_key}} if result.get("lane_change") is not None else {}
        kept.put(d, digests[d], fit=result["fit"], check=result["check"], **extra)

    # Longest drivers first: the last task to finish is a short one (results do not depend on the order).
    todo.sort(key=lambda d: -sum(len(s.gap) for s in by_driver[d]))
    results, errors = map_keys(_calibrate_driver, todo, shared=shared, workers=workers, ray=ray, desc="calibrate",
                               progress=progress, on_result=store_result)
    for d, result in results.items():
        if result["error"] is not None:
            errors[d] = result["error"]
        else:
            done[d] = result

    styles = table.groupby("driver_id")["style"].first() if "style" in table.columns else pd.Series(dtype=str)
    profiles = []
    for d in drivers:
        if d not in done:
            continue
        fit, (rmse, nrmse) = done[d]["fit"], done[d]["check"]
        lc = done[d].get("lane_change") if lane_targets is not None else None
        p = IDMParams(*fit["params"])
        profiles.append(Profile(
            driver_id=d, style=str(styles[d]) if d in styles.index else None,
            accel=p.accel, decel=p.decel, tau=p.tau, min_gap=p.min_gap, desired_speed=p.desired_speed, delta=p.delta,
            spacing_rmse=rmse, spacing_nrmse=nrmse, fit_rmse=fit["fit_rmse"],
            segments=len(segments) if pooled else len(by_driver[d]), replay_steps=fit["replay_steps"],
            reference_speed=rules[d].reference_speed,
            lane_change=dict(lc["params"]) if lc else None,
            lane_change_fit={k: v for k, v in lc.items() if k not in ("params", "key")} if lc else None,
        ))
    if errors:
        raise DriversFailedError("calibrate", errors, profiles)
    return profiles


def _lane_change_setup(table: pd.DataFrame) -> tuple[dict | None, object]:
    """The LC2013 fit's targets per driver and probe road, for a table with the lane-change
    columns and at least one change recorded; (None, None) otherwise (profiles as without)."""
    from driverstyle.metrics import has_lane_changes

    if not has_lane_changes(table) or not (table["lane_change"] != 0).any():
        return None, None
    from driverstyle.lane_calibrate import driver_targets
    from driverstyle.scenario import load_scenario
    from driverstyle.sim.lc2013 import ProbeRoad

    return driver_targets(table), ProbeRoad.from_scenario(load_scenario("lane_changing"))


def _on_speed_factor_grid(p: IDMParams, reference_speed: float | None) -> IDMParams:
    """``p`` with v0 as SUMO drives a vType of speedFactor v0 / V_ref on a V_ref road (unchanged without V_ref)."""
    if reference_speed is None:
        return p
    v0 = DesiredSpeed(mode="relative", reference_speed=reference_speed).on_reference_road(p.desired_speed)
    return IDMParams(p.accel, p.decel, p.tau, p.min_gap, v0, p.delta)


def _sumo_id(text: str) -> str:
    # SUMO ids must not hold spaces and some separators; keep them readable.
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", text)


def vtype_xml(profile: Profile, *, desired_speed: str = DEFAULT_MODE, reference_speed: float | None = None,
              type_id: str | None = None) -> str:
    """One SUMO ``<vType>`` element (a line) driving ``profile``'s IDM, for any network.

    ``desired_speed`` "relative" (the default): ``speedFactor`` = v0 / V_ref (4 decimals, as SUMO
    rounds it) with SUMO's default ``desiredMaxSpeed``, so the driver wants the same fraction of
    every lane's limit, and slows where it drops (a junction's turn) as SUMO's own cars do; V_ref is
    ``reference_speed`` if given, else the profile's (a :class:`DriverstyleError` with neither).
    "absolute": v0 on any lane whatever its limit (``desiredMaxSpeed`` = v0 / 100 with
    ``speedFactor`` 100), for studies on the recording road itself. Either way ``speedDev="0"``,
    ``maxSpeed`` SUMO's default and ``emergencyDecel`` 9 m/s² (:func:`driverstyle.sim.sumo.idm_vtype_attributes`).
    ``type_id`` defaults to ``driver_<driver id>``."""
    rule = profile.desired_speed_rule(desired_speed, reference_speed)
    factor = rule.speed_factor(profile.desired_speed) if rule.relative else None
    type_id = type_id if type_id is not None else "driver_" + _sumo_id(profile.driver_id)
    lane_change = ""
    if profile.lane_change is not None:  # the driver's fitted LC2013 (tables with lane changes)
        from driverstyle.sim.lc2013 import lc2013_attributes

        lane_change = " " + lc2013_attributes(profile.lane_change)
    return f"<vType id={quoteattr(type_id)} {idm_vtype_attributes(profile.idm, speed_factor=factor)}{lane_change}/>"


def profiles_xml(profiles: list[Profile], *, desired_speed: str = DEFAULT_MODE, reference_speed: float | None = None) -> str:
    """SUMO additional file: one IDM vType per driver (:func:`vtype_xml`), one vTypeDistribution
    per style. Load with ``sumo -a profiles.xml``."""
    how = ("relative to each lane's speed limit (speedFactor = v0 / V_ref)" if desired_speed == "relative"
           else "absolute (v0 on any lane, whatever its limit)")
    lines = ['<?xml version="1.0" encoding="UTF-8"?>\n',
             f"<!-- driverstyle calibrate: IDM per driver, fitted by leader replay (SI units); desired speed {how} -->\n",
             *(["<!-- lane changes: SUMO's LC2013 per driver, fitted to its recorded lane-change rate, accepted gaps and "
                "right-lane share on a probe road like the lane_changing scenario -->\n"] if any(p.lane_change for p in profiles) else []),
             "<additional>\n"]
    for p in profiles:
        lines.append(f"    {vtype_xml(p, desired_speed=desired_speed, reference_speed=reference_speed)}\n")
    groups: dict[str, list[str]] = {}
    for p in profiles:
        groups.setdefault(p.style or "all", []).append("driver_" + _sumo_id(p.driver_id))
    for style, ids in sorted(groups.items()):
        lines.append(f'    <vTypeDistribution id={quoteattr("style_" + _sumo_id(style))} vTypes="{" ".join(ids)}"/>\n')
    lines.append("</additional>\n")
    return "".join(lines)


def write_profiles(profiles: list[Profile], out: str | Path, *, desired_speed: str = DEFAULT_MODE,
                   reference_speed: float | None = None) -> tuple[Path, Path]:
    """Write ``out`` (.xml, :func:`profiles_xml`) and the JSON beside it, both atomically (the
    XML's rule is checked for every profile before either is written). A ``reference_speed``
    given replaces every profile's V_ref, in the JSON too."""
    out = Path(out)
    if out.suffix.lower() != ".xml":
        raise DriverstyleError(f"{out}: the profiles file must end in .xml (the JSON goes beside it)")
    if reference_speed is not None:
        given = desired_speed_rule("relative", given=reference_speed).reference_speed
        profiles = [replace(p, reference_speed=given) for p in profiles]
    xml = profiles_xml(profiles, desired_speed=desired_speed)
    # The lane-change keys only where fitted: profiles of tables without lane changes are as before.
    rows = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(p).items()
             if not (k in ("lane_change", "lane_change_fit") and v is None)} for p in profiles]
    json_path = out.with_suffix(".json")
    atomic_write(out, lambda tmp: tmp.write_text(xml))
    atomic_write(json_path, lambda tmp: tmp.write_text(json.dumps(rows, indent=2)))
    return out, json_path


def read_profiles(path: str | Path) -> list[Profile]:
    """``profiles.json`` → the profiles (e.g. to export them again, or into another network with
    :func:`vtype_xml`); files written before V_ref was kept read with ``reference_speed`` None."""
    path = Path(path)
    names = {f.name for f in fields(Profile)}
    try:
        rows = json.loads(path.read_text())
        return [Profile(**{k: (math.nan if v is None and k in ("spacing_rmse", "spacing_nrmse", "fit_rmse") else v)
                           for k, v in r.items() if k in names}) for r in rows]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DriverstyleError(f"{path}: not a driverstyle profiles.json ({type(exc).__name__}: {exc})") from None


def load_profiles(path: str | Path) -> dict[str, IDMParams]:
    """``profiles.json`` → IDM per driver (for ``evaluate``)."""
    path = Path(path)
    try:
        rows = json.loads(path.read_text())
        return {str(r["driver_id"]): IDMParams(r["accel"], r["decel"], r["tau"], r["min_gap"], r["desired_speed"], r["delta"]) for r in rows}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DriverstyleError(f"{path}: not a driverstyle profiles.json ({type(exc).__name__}: {exc})") from None
