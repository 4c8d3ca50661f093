"""LC2013 per driver: SUMO's own lane changing fitted to a driver's recorded lane changes.

``calibrate`` calls :func:`fit_lane_changes` for every driver of a table with the lane-change
columns, after its IDM fit. The targets (:class:`LaneChangeTargets`, from
:func:`driverstyle.lanes.lane_change_stats`) are the driver's lane changes per km, its median
accepted lead and lag gaps (m) and its share of time in the rightmost lane. Candidates of
LC2013's ``lcSpeedGain, lcCooperative, lcAssertive, lcKeepRight`` are driven by SUMO on the probe
road (:mod:`driverstyle.sim.lc2013`: the ``lane_changing`` scenario's highway and traffic), as
probes with the driver's calibrated IDM, many candidates in one run, and scored by
:func:`lane_change_loss`. The search is small, three stages of a few SUMO runs each
(:data:`STAGE_RUNS`, every run its own traffic):

1. a coarse grid over lcSpeedGain × lcKeepRight (the two that set how often a driver changes;
   lcAssertive and lcCooperative at SUMO's default 1);
2. a finer grid around the best of 1, with lcAssertive (the gaps accepted) and lcCooperative
   varied at that point;
3. the best few of 1–2 measured again on fresh traffic, and the best of them taken.

A candidate's figures are pooled over every run it drove in, and it is ranked with its rate at
the worse end of ± :data:`RATE_SPREAD` standard errors over those runs: a candidate that was
lucky once is not kept for it, nor one whose rate swings between runs.

A driver recorded without a lane change gets :data:`~driverstyle.sim.lc2013.NO_LANE_CHANGES`
(no change for speed, to cooperate or to keep right) without a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from itertools import product

import numpy as np

from driverstyle.sim.lc2013 import LC2013_BOUNDS, NO_LANE_CHANGES, ProbeFigures, ProbeRoad, pool_figures, run_probe_road

#: Changes per km added to both rates before their log ratio is taken: a rate near 0 is
#: compared on the scale of a change in 20 km, not blown up.
RATE_FLOOR = 0.05
#: Weights of the loss's terms beside the log rate ratio's (1): each log gap ratio; the right-lane share.
GAP_WEIGHT = 0.25
RIGHT_WEIGHT = 1.0
#: Stage 1's grid, and how many of the best are measured again in stage 3.
SPEED_GAINS = (0.2, 1.0, 3.0, 10.0)
KEEP_RIGHTS = (0.0, 0.3, 1.0, 3.0)
RECHECKED = 6
#: SUMO runs per stage, each on its own traffic (seed). A vType's rate swings between traffic
#: realisations more than its probes' spread within one run shows: with lcSpeedGain and
#: lcKeepRight both > 0 some probes flip between a keep-right and a speed-gain change over and
#: over (up to 40 changes in one 4.2-km trip), in some runs far more than in others (one vType:
#: 0.56–1.13 changes/km over five runs of ~150 probes each, each run's own standard error ~0.1;
#: ~10 probes per candidate of a 16-candidate run: 0.07–0.93). With one run per stage, such a
#: vType was chosen on a lucky pair of runs and missed its driver by 3× in other traffic
#: (README). A run costs a few seconds.
STAGE_RUNS = 3
#: Standard errors (over runs) either side of a candidate's pooled rate at which its rate term is
#: taken when candidates are ranked, the worse end: a rate that swings scores its spread, not its
#: mean. 1: the usual error band, not tuned.
RATE_SPREAD = 1.0
#: Seconds vehicles enter the probe road for, per run (with the probe road's 10 % probes, ~10
#: probes, ~40 km, per candidate of a 16-candidate run).
INFLOW_SECONDS = 3600.0
#: Bump when a change alters what a fit would be (calibrate's store then fits the LC2013 again).
FIT_VERSION = 4


def fit_settings(road: ProbeRoad) -> dict:
    """What a stored LC2013 fit is valid for: this search's version and settings, and the road."""
    return {"version": FIT_VERSION, "inflow_seconds": INFLOW_SECONDS, "speed_gains": list(SPEED_GAINS),
            "keep_rights": list(KEEP_RIGHTS), "rechecked": RECHECKED, "stage_runs": STAGE_RUNS, "rate_spread": RATE_SPREAD, "road": repr(road)}


@dataclass(frozen=True, kw_only=True)
class LaneChangeTargets:
    """A driver's recorded lane changes (the fit's targets)."""

    lane_changes: int
    km: float
    per_km: float  # changes per km
    lead_gap: float  # m, median accepted gap to the new leader (NaN: none)
    lag_gap: float  # m, to the new follower
    right_lane_share: float  # share of rows in lane 0

    def __post_init__(self) -> None:
        if self.lane_changes < 0 or not (math.isfinite(self.km) and self.km >= 0):
            raise ValueError(f"lane-change targets: lane_changes={self.lane_changes!r}, km={self.km!r} must be ≥ 0")


def driver_targets(table) -> dict[str, LaneChangeTargets]:
    """Each driver's :class:`LaneChangeTargets` from a table with the lane-change columns."""
    from driverstyle.lanes import lane_change_stats

    return {r["group"]: LaneChangeTargets(lane_changes=r["lane_changes"], km=r["km"], per_km=r["per_km"], lead_gap=r["lead_gap"],
                                          lag_gap=r["lag_gap"], right_lane_share=r["right_lane_share"])
            for r in lane_change_stats(table, by="driver_id")}


def _log_ratio(sim: float, obs: float) -> float | None:
    if not math.isfinite(obs):
        return None  # nothing recorded to match
    if not math.isfinite(sim):
        return 1.0  # recorded, never simulated: as bad as a factor e off
    return math.log(max(sim, 0.5) / max(obs, 0.5)) ** 2


def lane_change_loss(fig: ProbeFigures, target: LaneChangeTargets, *, rate_error: float = 0.0) -> float:
    """How far ``fig`` is from ``target`` (dimensionless, lower is better): the squared log ratio
    of the rates (each + :data:`RATE_FLOOR`; with ``rate_error`` (changes/km) the simulated rate
    taken at the worse end of ± ``rate_error``), :data:`GAP_WEIGHT` × the squared log ratio of
    each median gap recorded (1 where the candidate made no such change), :data:`RIGHT_WEIGHT` ×
    the squared difference of the right-lane shares."""
    if math.isfinite(fig.per_km):
        ends = (max(fig.per_km - rate_error, 0.0), fig.per_km + rate_error)
        loss = max(math.log((r + RATE_FLOOR) / (target.per_km + RATE_FLOOR)) ** 2 for r in ends)
    else:
        loss = 10.0
    for sim, obs in ((fig.lead_gap, target.lead_gap), (fig.lag_gap, target.lag_gap)):
        term = _log_ratio(sim, obs)
        if term is not None:
            loss += GAP_WEIGHT * term
    if math.isfinite(fig.right_lane_share) and math.isfinite(target.right_lane_share):
        loss += RIGHT_WEIGHT * (fig.right_lane_share - target.right_lane_share) ** 2
    return loss


def rate_error(runs: list[ProbeFigures]) -> float:
    """Standard error (changes/km) of the rate pooled over ``runs`` (a ratio estimator over the
    runs, each weighted by its km); 0 below two runs with km."""
    runs = [f for f in runs if f.km > 0]
    if len(runs) < 2:
        return 0.0
    km = np.array([f.km for f in runs])
    changes = np.array([f.lane_changes for f in runs], dtype=float)
    rate = changes.sum() / km.sum()
    n = len(runs)
    return float(math.sqrt(n / (n - 1) * np.sum((changes - rate * km) ** 2)) / km.sum())


def _clip(name: str, value: float) -> float:
    lo, hi = LC2013_BOUNDS[name]
    return float(min(max(value, lo), hi))


def _candidate(sg: float, coop: float, ass: float, kr: float) -> tuple[float, float, float, float]:
    return (_clip("lcSpeedGain", sg), _clip("lcCooperative", coop), _clip("lcAssertive", ass), _clip("lcKeepRight", kr))


def _as_params(c: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip(("lcSpeedGain", "lcCooperative", "lcAssertive", "lcKeepRight"), c))


def fit_lane_changes(target: LaneChangeTargets, vtype_for, *, road: ProbeRoad, seed: int) -> dict:
    """The driver's LC2013 parameters (see the module). ``vtype_for(params, type_id)``: the
    driver's ``<vType>`` element with those LC2013 parameters (its calibrated IDM). Returns
    ``{"params": {...}, "recorded": {...}, "simulated": {...}, "loss", "sumo_runs"}``, the two
    figure dicts with ``per_km, lead_gap, lag_gap, right_lane_share`` (NaN as None), the
    simulated ones pooled over the runs the chosen candidate was measured in (with
    ``per_km_error``, the rate's standard error over them, and ``runs``); ``loss`` is the one the
    choice was made on."""
    recorded = {"lane_changes": target.lane_changes, "km": target.km, "per_km": target.per_km, "lead_gap": target.lead_gap,
                "lag_gap": target.lag_gap, "right_lane_share": target.right_lane_share}
    if target.lane_changes == 0:
        return {"params": dict(NO_LANE_CHANGES), "recorded": _clean(recorded), "simulated": None, "loss": None, "sumo_runs": 0}
    road = replace(road, inflow_duration=INFLOW_SECONDS)
    each_run: dict[tuple, list[ProbeFigures]] = {}  # a candidate's figures in every run it drove in
    runs = 0

    def measure(cands: list[tuple], stage: int) -> None:
        nonlocal runs
        cands = list(dict.fromkeys(cands))
        ids = [f"cand{i:02d}" for i in range(len(cands))]
        xml = "<additional>\n" + "".join(f"    {vtype_for(_as_params(c), i)}\n" for c, i in zip(cands, ids)) + "</additional>\n"
        for k in range(STAGE_RUNS):
            figs = run_probe_road(road, xml, ids, seed=seed + stage * STAGE_RUNS + k)
            runs += 1
            for c, i in zip(cands, ids):
                each_run.setdefault(c, []).append(figs[i])

    def loss(c: tuple) -> float:
        return lane_change_loss(pool_figures(each_run[c]), target, rate_error=RATE_SPREAD * rate_error(each_run[c]))

    def best(n: int, among=None) -> list[tuple]:
        return sorted(among or each_run, key=lambda c: (loss(c), c))[:n]

    measure([_candidate(sg, 1.0, 1.0, kr) for sg, kr in product(SPEED_GAINS, KEEP_RIGHTS)], 0)
    sg, coop, ass, kr = best(1)[0]
    around = [_candidate(sg * f, coop, ass, k) for f, k in product((0.5, 0.75, 1.33, 2.0), (kr * 0.5, kr, kr * 2.0 if kr else 0.15))]
    around += [_candidate(sg, coop, a, kr) for a in (0.6, 1.5, 3.0)] + [_candidate(sg, c, ass, kr) for c in (0.2, 0.6)]
    measure(around, 1)
    finalists = best(RECHECKED)
    measure(finalists, 2)
    chosen = best(1, among=finalists)[0]
    simulated = {**pool_figures(each_run[chosen]).summary(), "per_km_error": rate_error(each_run[chosen]), "runs": len(each_run[chosen])}
    return {"params": _as_params(chosen), "recorded": _clean(recorded), "simulated": _clean(simulated),
            "loss": float(loss(chosen)), "sumo_runs": runs}


def _clean(values: dict) -> dict:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in values.items()}
