"""SUMO's own lane changing (LC2013) for exported drivers: the probe road and its measurements.

``calibrate`` fits each driver's LC2013 parameters (:data:`LC2013_PARAMS`) so that SUMO itself,
with no driverstyle at run time, changes lanes as the driver did. It measures candidates on the
*probe road*: the ``lane_changing`` scenario's highway (its net, lanes and limit) with traffic
like that scenario's (its background density, desired speeds and IDM, SUMO's default LC2013 for
the background: plain SUMO, as a study that loads ``profiles.xml`` runs it), entering at the
road's start for a while; a share of the entering vehicles are *probes* of the vTypes measured,
taken in turn. Each probe drives the whole road. The figures of a vType (:class:`ProbeFigures`)
are measured between :attr:`ProbeRoad.warmup` m (insertion and its first sorting over the lanes
done) and :attr:`ProbeRoad.end_margin` m before the road's end, from SUMO's lane-change output.

Gaps follow the table's conventions (bumper to bumper, m): SUMO's lane-change output gives the
gaps to the new leader and follower in the target lane bumper to bumper (checked against its
FCD positions: ``leaderGap`` = leader rear − ego front, minGap not taken off), and a gap beyond
:data:`~driverstyle.types.GAP_RANGE` counts as none, as does SUMO's ``None``.
"""

from __future__ import annotations

import math
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from driverstyle.types import GAP_RANGE, DriverstyleError, IDMParams

#: LC2013's parameters that calibrate fits, with their (low, high) search bounds (dimensionless;
#: SUMO's defaults: 1, 1, 1, 1). lcSpeedGain: eagerness to change for speed; lcCooperative:
#: willingness to change to let others in; lcAssertive: accepts gaps of (safe gap / it);
#: lcKeepRight: eagerness to return to the right.
LC2013_PARAMS: tuple[str, ...] = ("lcSpeedGain", "lcCooperative", "lcAssertive", "lcKeepRight")
LC2013_BOUNDS: dict[str, tuple[float, float]] = {
    "lcSpeedGain": (0.0, 20.0), "lcCooperative": (0.0, 1.0), "lcAssertive": (0.5, 5.0), "lcKeepRight": (0.0, 20.0),
}
#: What a driver recorded without any lane change gets: no change for speed, to cooperate or to
#: keep right (strategic changes, to follow a route, stay SUMO's).
NO_LANE_CHANGES: dict[str, float] = {"lcSpeedGain": 0.0, "lcCooperative": 0.0, "lcAssertive": 1.0, "lcKeepRight": 0.0}


def check_lc2013(params: dict[str, float], what: str = "LC2013 parameters") -> dict[str, float]:
    """``params`` with every key of :data:`LC2013_PARAMS` inside its bounds, as floats; a
    :class:`DriverstyleError` naming the first bad one otherwise."""
    out = {}
    for name in LC2013_PARAMS:
        if name not in params:
            raise DriverstyleError(f"{what}: missing {name!r}; give {', '.join(LC2013_PARAMS)}")
        value = params[name]
        lo, hi = LC2013_BOUNDS[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not lo <= value <= hi:
            raise DriverstyleError(f"{what}: {name}={value!r} is outside [{lo:g}, {hi:g}]")
        out[name] = float(value)
    return out


def lc2013_attributes(params: dict[str, float]) -> str:
    """The vType attributes of SUMO's LC2013 with ``params`` (:data:`LC2013_PARAMS`)."""
    params = check_lc2013(params)
    return 'laneChangeModel="LC2013" ' + " ".join(f'{k}="{params[k]:.6g}"' for k in LC2013_PARAMS)


@dataclass(frozen=True, kw_only=True)
class ProbeRoad:
    """The probe road (see the module): SI units.

    ``density``: background vehicles per km over all lanes entering the road (its flow is
    density × the mean desired speed); ``probe_share``: the share of entering vehicles that are
    probes; ``inflow_duration``: s vehicles enter for (the run then lasts until all have left)."""

    net_file: Path
    edge: str
    length: float  # m
    lanes: int
    density: float  # veh/km, all lanes
    desired_speed: tuple[float, float]  # m/s, the background's v0, uniform
    background_idm: IDMParams  # a, b, T, s0, δ (v0 drawn from desired_speed)
    vehicle_length: float = 5.0  # m
    # Few probes, so that each drives in the scenario's background traffic as the recorded ego did,
    # whichever probes (one driver's candidates, or a whole study's drivers) share the road: with
    # 30 % a fit's rates did not carry over to a road shared by other drivers' probes (README).
    probe_share: float = 0.1
    inflow_duration: float = 600.0  # s
    warmup: float = 500.0  # m
    end_margin: float = 300.0  # m
    step_length: float = 0.1  # s

    def __post_init__(self) -> None:
        for name in ("length", "density", "vehicle_length", "inflow_duration", "step_length"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise DriverstyleError(f"probe road: {name}={value!r} must be a positive number")
        if not 0 < self.probe_share < 1:
            raise DriverstyleError(f"probe road: probe_share={self.probe_share!r} must be in (0, 1)")
        if not 0 <= self.warmup < self.length - self.end_margin:
            raise DriverstyleError(f"probe road: warmup={self.warmup!r} m and end_margin={self.end_margin!r} m leave no "
                                   f"stretch of the {self.length:g} m road to measure")
        lo, hi = self.desired_speed
        if not 0 < lo <= hi:
            raise DriverstyleError(f"probe road: desired_speed={self.desired_speed!r} must be 0 < low ≤ high (m/s)")

    @property
    def measured_length(self) -> float:
        """m of each probe's trip that is measured."""
        return self.length - self.end_margin - self.warmup

    @classmethod
    def from_scenario(cls, scenario, **overrides) -> "ProbeRoad":
        """The road and traffic of a scenario with lane changes (``lane_changing``): its net, edge,
        lanes, the background's density ((min + max count) / 2 over behind + ahead m), desired
        speeds, IDM and length."""
        bg = scenario.raw["background"]
        count = sum(bg["count"]) / 2.0
        idm = bg["idm"]
        lo, hi = (float(v) for v in bg["desired_speed"])
        values = dict(
            net_file=Path(scenario.net_file), edge=scenario.edge, length=float(scenario.edge_length), lanes=int(scenario.lanes),
            density=count / ((float(bg["behind"]) + float(bg["ahead"])) / 1000.0), desired_speed=(lo, hi),
            background_idm=IDMParams(accel=float(idm["accel"]), decel=float(idm["decel"]), tau=float(idm["tau"]),
                                     min_gap=float(idm["min_gap"]), desired_speed=hi, delta=float(idm.get("delta", 4.0))),
            vehicle_length=float(bg.get("length", 5.0)), step_length=float(scenario.step_length),
        )
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True, kw_only=True)
class ProbeFigures:
    """One vType's lane changes on the probe road (measured stretch only)."""

    probes: int  # probes of the vType that drove the whole road
    km: float  # km measured
    lane_changes: int
    lead_gaps: tuple[float, ...]  # m, accepted gap to the new leader of each change (those with one within 200 m)
    lag_gaps: tuple[float, ...]  # m, to the new follower
    right_lane_share: float  # share of the measured distance driven in lane 0 (the rightmost)

    @property
    def per_km(self) -> float:
        return self.lane_changes / self.km if self.km > 0 else float("nan")

    @property
    def lead_gap(self) -> float:
        """Median accepted lead gap, m (NaN: none)."""
        return float(np.median(self.lead_gaps)) if self.lead_gaps else float("nan")

    @property
    def lag_gap(self) -> float:
        return float(np.median(self.lag_gaps)) if self.lag_gaps else float("nan")

    def summary(self) -> dict:
        """``lane_changes, km, per_km, lead_gap, lag_gap, right_lane_share`` (NaN: none)."""
        return {"lane_changes": self.lane_changes, "km": self.km, "per_km": self.per_km, "lead_gap": self.lead_gap,
                "lag_gap": self.lag_gap, "right_lane_share": self.right_lane_share}


def pool_figures(figures: list[ProbeFigures]) -> ProbeFigures:
    """One vType's figures over several runs (or several vTypes' over one): probes, km and changes
    summed, gaps joined, the right-lane share weighted by km (a run whose probes drove no measured
    km, share NaN, adds nothing to it)."""
    km = sum(f.km for f in figures)
    with_km = [f for f in figures if f.km > 0]
    right = sum(f.right_lane_share * f.km for f in with_km) / km if with_km else float("nan")
    return ProbeFigures(probes=sum(f.probes for f in figures), km=km, lane_changes=sum(f.lane_changes for f in figures),
                        lead_gaps=tuple(g for f in figures for g in f.lead_gaps), lag_gaps=tuple(g for f in figures for g in f.lag_gaps),
                        right_lane_share=right)


def probe_routes(road: ProbeRoad, vtype_ids: list[str], *, seed: int) -> str:
    """The routes file (text) of the probe road: the background's vType, and vehicles entering at
    the road's start (Poisson arrivals, one in ``road.probe_share`` a probe of ``vtype_ids`` in
    turn; the probes' vTypes come from another file, e.g. ``profiles.xml``)."""
    if not vtype_ids:
        raise DriverstyleError("the probe road needs at least one vType to measure")
    rng = np.random.default_rng(seed)
    idm = road.background_idm
    mean_v0 = 0.5 * sum(road.desired_speed)
    flow = road.density * mean_v0 / 1000.0  # veh/s
    lines = ['<?xml version="1.0" encoding="UTF-8"?>\n<routes>\n',
             f'    <vType id="background" carFollowModel="IDM" accel="{idm.accel:g}" decel="{idm.decel:g}" tau="{idm.tau:g}" '
             f'minGap="{idm.min_gap:g}" delta="{idm.delta:g}" length="{road.vehicle_length:g}" speedDev="0" '
             f'desiredMaxSpeed="{road.desired_speed[1]:g}" emergencyDecel="9" laneChangeModel="LC2013"/>\n',
             f'    <route id="probe_road" edges={quoteattr(road.edge)}/>\n']
    t, k, probe = 0.0, 0, 0
    while True:
        t += rng.exponential(1.0 / flow)
        if t >= road.inflow_duration:
            break
        lane = int(rng.integers(road.lanes))
        if rng.random() < road.probe_share:
            vtype, vid = vtype_ids[probe % len(vtype_ids)], f"probe{probe:05d}"
            probe += 1
            extra = ""
        else:
            vtype, vid = "background", f"bg{k:05d}"
            k += 1
            # v0 uniform over the background's range: a speed factor of the road's limit-free desiredMaxSpeed.
            extra = f' speedFactor="{rng.uniform(*road.desired_speed) / road.desired_speed[1]:.4f}"'
        lines.append(f'    <vehicle id="{vid}" type={quoteattr(vtype)} route="probe_road" depart="{t:.1f}" departLane="{lane}" '
                     f'departSpeed="desired"{extra}/>\n')
    lines.append("</routes>\n")
    return "".join(lines)


def run_probe_road(road: ProbeRoad, vtypes_xml: str, vtype_ids: list[str], *, seed: int,
                   binary: str | None = None, workdir: str | Path | None = None) -> dict[str, ProbeFigures]:
    """Run the ``sumo`` binary on the probe road with the vTypes of ``vtypes_xml`` (an additional
    file's text: ``<additional>`` with ``<vType>`` elements, e.g. ``profiles.xml``) as probes of
    ``vtype_ids``; SUMO's ``--seed`` and the arrivals from ``seed``. Returns each vType's figures."""
    from driverstyle.sim.network import run_tool
    from driverstyle.sim.sumo import _ensure_sumo_home, sumo_binary

    _ensure_sumo_home()
    with tempfile.TemporaryDirectory(prefix="driverstyle-probe-", dir=workdir) as tmp:
        folder = Path(tmp)
        (folder / "routes.rou.xml").write_text(probe_routes(road, vtype_ids, seed=seed))
        (folder / "vtypes.add.xml").write_text(vtypes_xml)
        args = [binary or sumo_binary("sumo"), "-n", str(road.net_file), "-a", str(folder / "vtypes.add.xml"),
                "-r", str(folder / "routes.rou.xml"), "--step-length", f"{road.step_length:g}", "--seed", str(int(seed) % 2**31),
                "--lanechange-output", str(folder / "lc.xml"), "--tripinfo-output", str(folder / "trips.xml"),
                "--device.tripinfo.probability", "1", "--collision.action", "warn", "--no-step-log", "true",
                "--no-warnings", "true", "--time-to-teleport", "300"]
        run_tool(args, "sumo on the probe road")
        return _figures(road, folder, vtype_ids)


def _depart_lanes(folder: Path) -> dict[str, int]:
    return {v.get("id"): int(v.get("departLane")) for v in ET.parse(folder / "routes.rou.xml").getroot().iter("vehicle")}


def _figures(road: ProbeRoad, folder: Path, vtype_ids: list[str]) -> dict[str, ProbeFigures]:
    types: dict[str, str] = {}
    arrived: dict[str, int] = {t: 0 for t in vtype_ids}
    for trip in ET.parse(folder / "trips.xml").getroot().iter("tripinfo"):
        vtype = trip.get("vType")
        # Only probes that drove the whole measured stretch count (the rest, none when every
        # vehicle arrives, would bias the rate with unmeasured kilometres).
        if vtype in arrived and float(trip.get("routeLength", 0.0)) >= road.length - road.end_margin:
            types[trip.get("id")] = vtype
            arrived[vtype] += 1
    lo, hi = road.warmup, road.length - road.end_margin
    changes = {t: 0 for t in vtype_ids}
    lead = {t: [] for t in vtype_ids}
    lag = {t: [] for t in vtype_ids}
    lanes_along: dict[str, list[tuple[float, int]]] = {}  # probe → (pos m, lane from there on)
    depart = _depart_lanes(folder)
    for c in ET.parse(folder / "lc.xml").getroot().iter("change"):
        vid = c.get("id")
        vtype = types.get(vid)
        if vtype not in changes:
            continue
        pos = float(c.get("pos"))
        lanes_along.setdefault(vid, [(0.0, depart[vid])]).append((pos, int(c.get("to").rsplit("_", 1)[1])))
        if not lo <= pos <= hi:
            continue
        changes[vtype] += 1
        for key, out in (("leaderGap", lead), ("followerGap", lag)):
            value = c.get(key)
            if value in (None, "None", ""):
                continue
            gap = float(value)
            if gap <= GAP_RANGE:
                out[vtype].append(gap)
    right = {t: 0.0 for t in vtype_ids}
    for vid, vtype in types.items():
        if vtype not in right:
            continue
        along = lanes_along.get(vid, [(0.0, depart[vid])]) + [(hi, -1)]
        for (start, lane), (end, _) in zip(along, along[1:]):
            if lane == 0:
                right[vtype] += max(0.0, min(end, hi) - max(start, lo))
    out = {}
    for t in vtype_ids:
        km = arrived[t] * road.measured_length / 1000.0
        out[t] = ProbeFigures(probes=arrived[t], km=km, lane_changes=changes[t], lead_gaps=tuple(lead[t]),
                              lag_gaps=tuple(lag[t]), right_lane_share=right[t] / 1000.0 / km if km > 0 else float("nan"))
    return out
