"""``crosscheck``: does a learned driver behave the same in highway-env as in SUMO?

For each driver: (a) leader replay, the same scripted leader in both simulators, the follower
being the learned policy with that driver's embedding and, where the model knows them, the
driver's true IDM parameters (the expert); (b) free episodes of the scenario (default
``car_following``) in both simulators from the same seeded initial conditions, each episode's
controller :func:`~driverstyle.drive.episode_controller` (drive's, the same draws everywhere).

Learned lane changes: in a scenario whose ego changes lanes (``lane_changing``), a model with
the lane-change head changes lanes in every simulator: in SUMO through ``changeLaneRelative``
(SUMO's learned lane-change mode: no immediate collision), in highway-env through its LANE_LEFT /
LANE_RIGHT meta-actions (the target lane its steering controller follows) under the same check,
:func:`~driverstyle.sim.highway.lane_change_is_safe`; in both, only decisions that MOBIL's safety
criterion passes (:mod:`driverstyle.lane_safety`, in the controller). The free episodes' lane-change rates are
compared per driver (``lane_changes`` in crosscheck.json).

highway-env runs in two modes (``driverstyle/sim/highway.py``):

- native (:class:`~driverstyle.sim.highway.NativeHighwaySim`), the cross-simulator figure:
  highway-env's own ``IDMVehicle`` traffic (its IDM and MOBIL), its kinematics at its own
  simulation frequency and its neighbour search; the learned driver acts through
  ``ContinuousAction`` (longitudinal), the replayed leader is integrated by highway-env;
- matched (:class:`~driverstyle.sim.highway.HighwaySim`), the control: SUMO's IDM, update order
  and neighbour rule swapped into highway-env, so an expert agrees to ~1e-14 m by construction.

Writes ``DIR/crosscheck.json``: one object per driver, the matched figures under the keys of
docs/ARCHITECTURE.md (``sumo``, ``highway_env``, ``replay_gap_rmse``, ``expert_replay_gap_rmse``)
and the native ones under ``native`` (``highway_env``, ``replay_gap_rmse``,
``expert_replay_gap_rmse``, ``simulation_hz``, ``clipped_commands``, ``floored_commands``);
in a scenario whose ego changes lanes also ``lane_changes``: ``sumo``, ``highway_env`` (matched)
and ``native``, each ``per_km``, ``lane_changes``, ``left``, ``right``, ``km``, ``lead_gap``,
``lag_gap`` (median accepted, m, or null), ``right_lane_share``, and for the two highway-env
modes ``lane_change_requests``, ``learned_lane_changes`` (executed) and ``refused_lane_changes``
(never safe within the 1-s hold).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from driverstyle.drive import PolicyController, seed_index, checked_scenario, choose_drivers, episode_controller, rollout_episodes
from driverstyle.lanes import lane_change_stats
from driverstyle.metrics import group_stats
from driverstyle.scenario import DEFAULT_SCENARIO, load_scenario
from driverstyle.sim.base import run_episode
from driverstyle.sim.highway import HighwaySim, NativeHighwaySim
from driverstyle.sim.sumo import SumoSim
from driverstyle.table import atomic_write
from driverstyle.types import POLICY_VTYPE_IDM, DriverstyleError, IDMParams

#: The simulators of a crosscheck, SUMO first: every highway-env figure is taken against it.
SIMULATORS = (SumoSim, HighwaySim, NativeHighwaySim)

REPLAY_DURATION = 60.0  # s


def scripted_leader(duration: float, dt: float, rng: np.random.Generator, *, start: float = 25.0) -> np.ndarray:
    """A leader speed profile (m/s, one per step from t = 0): a new target speed in [12, 30] m/s
    every 8 s, approached at −3…+1.5 m/s², and one hard brake (−6 m/s² down to 5 m/s)."""
    n = int(round(duration / dt)) + 1
    targets = rng.uniform(12.0, 30.0, int(duration // 8) + 2)
    brake_at = rng.uniform(0.3, 0.7) * duration
    v = np.empty(n)
    v[0] = start
    braking = False
    for k in range(1, n):
        t = k * dt
        if not braking and brake_at <= t < brake_at + 0.1:
            braking = True
        if braking:
            v[k] = max(5.0, v[k - 1] - 6.0 * dt)
            braking = v[k] > 5.0
            continue
        a = np.clip((targets[int(t // 8)] - v[k - 1]) / 2.0, -3.0, 1.5)
        v[k] = max(0.0, v[k - 1] + a * dt)
    return v


def _replay_gap_rmse(scenario, spec, controller_factory) -> dict[str, float]:
    """Follower gap RMSE (m) between SUMO and each highway-env mode on the same leader replay,
    keyed by the simulator's name; over the rows both followers drove (up to a collision) with
    the leader in view."""
    gaps = {}
    for sim_class in SIMULATORS:
        with sim_class(scenario) as sim:
            gaps[sim.name] = run_episode(sim, spec, controller=controller_factory())["gap"].to_numpy()
    sumo = gaps.pop(SumoSim.name)
    rmse = {}
    for name, gap in gaps.items():
        n = min(len(sumo), len(gap))
        # Rows where both followers see the leader (a gap beyond GAP_RANGE reads NaN in either).
        both = np.isfinite(sumo[:n]) & np.isfinite(gap[:n])
        rmse[name] = float(np.sqrt(np.mean((sumo[:n][both] - gap[:n][both]) ** 2))) if both.any() else float("nan")
    return rmse


def crosscheck(
    model,
    *,
    driver: str | None = None,
    style: str | None = None,
    scenario: str = DEFAULT_SCENARIO,
    episodes: int = 5,
    duration: float = 20.0,
    seed: int = 2,
    progress: bool = True,
) -> tuple[list[dict], pd.DataFrame]:
    """Per driver: the simulators' stats and the replay gap RMSEs (the module docstring's
    shape); and all free-episode rows (``source`` sumo, highway-env, highway-env-native)."""
    sc, duration = checked_scenario(model, scenario, duration, episodes, 1)
    replay_sc = load_scenario("leader_replay")
    if abs(replay_sc.step_length - model.dt) > 1e-9:
        raise DriverstyleError(f"the model's dt {model.dt} s cannot be matched by the replay scenario's {replay_sc.step_length} s")
    drivers = choose_drivers(model, driver=driver, style=style, all_drivers=driver is None and style is None)
    frames = []
    results = []
    bar = tqdm(total=len(drivers), desc="crosscheck", unit="driver", disable=None if progress else True)
    for driver_id in drivers:
        index = model.lookup([driver_id])
        rows_by_sim, native = {}, {"clipped_commands": 0, "floored_commands": 0}
        requests = {}  # simulator → the learned lane-change requests' fate (highway-env's adapters count it)
        for sim_class in SIMULATORS:
            with sim_class(sc) as sim:
                parts = []
                counts = dict.fromkeys(LANE_REQUEST_COUNTS, 0)
                expected = 0.0
                for _, k, ep_seed, _, spec in rollout_episodes(model, [driver_id], sc, episodes=episodes, duration=duration, seed=seed):
                    # drive's controller for the episode: the same lane-change draws in every simulator.
                    controller = episode_controller(model, index, ep_seed)
                    rows = run_episode(sim, spec, controller=controller)
                    expected += controller.expected_lane_changes
                    parts.append(rows.assign(driver_id=driver_id, episode_id=f"{driver_id}/ep{k:03d}/{sim.name}", source=sim.name,
                                             style=model.driver_styles.get(driver_id) or ""))
                    for key in counts:
                        counts[key] += getattr(sim, key, 0)
                    if isinstance(sim, NativeHighwaySim):
                        native["clipped_commands"] += sim.clipped_commands
                        native["floored_commands"] += sim.floored_commands
                        native["simulation_hz"] = sim.simulation_hz
                requests[sim.name] = counts if sim.name != SumoSim.name else {}
                requests[sim.name]["expected_lane_changes"] = expected
                rows_by_sim[sim.name] = pd.concat(parts, ignore_index=True).drop(columns="vehicle")
        frames += list(rows_by_sim.values())

        rng = np.random.default_rng([seed, seed_index(model, driver_id), 0x5245504C])
        leader = scripted_leader(REPLAY_DURATION, replay_sc.step_length, rng)
        truth = model.idm_params.get(driver_id)
        follower = IDMParams.from_columns(truth) if truth else POLICY_VTYPE_IDM
        spec = replay_sc.replay_episode(follower_idm=follower, speed=leader[0], gap=30.0, leader_speeds=leader, seed=seed)
        replay = _replay_gap_rmse(replay_sc, spec, lambda: PolicyController(model, index))
        expert = _replay_gap_rmse(replay_sc, spec, lambda: None) if truth else dict.fromkeys((HighwaySim.name, NativeHighwaySim.name))
        stats = {name: group_stats(rows, by="driver")[0] for name, rows in rows_by_sim.items()}
        native_name, matched_name = NativeHighwaySim.name, HighwaySim.name
        lane_changes = {}
        if sc.ego_lane_changes:
            lane_changes = {"lane_changes": {
                key: _lane_figures(rows_by_sim[name], requests[name])
                for key, name in (("sumo", SumoSim.name), ("highway_env", matched_name), ("native", native_name))
            }}
        results.append({
            "driver_id": driver_id,
            "style": model.driver_styles.get(driver_id),
            "sumo": stats[SumoSim.name],
            "highway_env": stats[matched_name],
            "replay_gap_rmse": replay[matched_name],
            "expert_replay_gap_rmse": expert[matched_name],
            "native": {
                "highway_env": stats[native_name],
                "replay_gap_rmse": replay[native_name],
                "expert_replay_gap_rmse": expert[native_name],
                **native,
            },
            **lane_changes,
        })
        bar.update()
    bar.close()
    return results, pd.concat(frames, ignore_index=True)


#: The highway-env adapters' counts of learned lane-change requests in an episode
#: (:meth:`~driverstyle.sim.highway.HighwaySim.request_lane_changes`), summed per driver.
LANE_REQUEST_COUNTS = ("lane_change_requests", "learned_lane_changes", "refused_lane_changes")


def _lane_figures(rows: pd.DataFrame, requests: dict) -> dict:
    """One driver's lane-change figures in one simulator (:func:`driverstyle.lanes.lane_change_stats`
    over its free episodes): ``per_km``, ``lane_changes``, ``left``, ``right``, ``km``,
    ``lead_gap``/``lag_gap`` (median accepted, m; None where no change had one) and
    ``right_lane_share``; with the controller's ``requests`` (``expected_lane_changes``, and
    highway-env's :data:`LANE_REQUEST_COUNTS`) and ``expected_per_km``: the expected learned
    requests per km, a second estimate of the rate the driver's draws realise (the count's
    mean; its spread over episodes is no smaller, since the path after a change moves it too)."""
    (stats,) = lane_change_stats(rows, by="driver_id")
    keys = ("per_km", "lane_changes", "left", "right", "km", "lead_gap", "lag_gap", "right_lane_share")
    out = {k: (None if isinstance(stats[k], float) and not np.isfinite(stats[k]) else stats[k]) for k in keys}
    out.update(requests)
    out["expected_per_km"] = requests["expected_lane_changes"] / stats["km"] if stats["km"] else None
    return out


def lane_change_order(results: list[dict], simulator: str) -> list[str]:
    """Styles sorted by their drivers' mean lane changes per km in ``simulator`` ("sumo",
    "highway_env" or "native"), fewest first; [] without lane-change figures."""
    by_style: dict[str, list[float]] = {}
    for r in results:
        figures = r.get("lane_changes", {}).get(simulator)
        if r["style"] and figures and figures["per_km"] is not None:
            by_style.setdefault(r["style"], []).append(figures["per_km"])
    return sorted(by_style, key=lambda s: float(np.mean(by_style[s])))


def _format_lane_changes(results: list[dict]) -> list[str]:
    def rel(a, b):
        return "—" if a is None or b is None or a == 0 else f"{(b - a) / a:+.0%}"

    def rate(f):
        return "—" if f["per_km"] is None else f"{f['per_km']:.2f} ({f['lane_changes']})"

    def expected(f):
        return "—" if f.get("expected_per_km") is None else f"{f['expected_per_km']:.2f}"

    lines = ["lane changes per km (count) in the free episodes, the learned decisions applied (those MOBIL's safety criterion "
             "passes): SUMO by changeLaneRelative under its learned lane-change mode, highway-env by its LANE_LEFT/LANE_RIGHT "
             "meta-actions under the same check (driverstyle.sim.highway.lane_change_is_safe)",
             "; expected: the expected learned requests per km (the draws' probabilities summed, the count's mean)",
             f"{'driver':<18} {'SUMO':>12} {'native':>12} {'Δ':>6} {'matched':>12} {'Δ':>6} {'refused native/matched':>23}"
             f" {'expected SUMO':>14} {'native':>7} {'Δ':>6} {'matched':>7} {'Δ':>6}"]
    for r in results:
        lc = r["lane_changes"]
        s, n, m = lc["sumo"], lc["native"], lc["highway_env"]
        lines.append(f"{r['driver_id']:<18} {rate(s):>12} {rate(n):>12} {rel(s['per_km'], n['per_km']):>6} "
                     f"{rate(m):>12} {rel(s['per_km'], m['per_km']):>6} {n['refused_lane_changes']:>11}/{m['refused_lane_changes']:<11}"
                     f" {expected(s):>14} {expected(n):>7} {rel(s['expected_per_km'], n['expected_per_km']):>6}"
                     f" {expected(m):>7} {rel(s['expected_per_km'], m['expected_per_km']):>6}")
    lines.append(f"style order by lane changes per km: SUMO {' < '.join(lane_change_order(results, 'sumo'))}; "
                 f"highway-env native {' < '.join(lane_change_order(results, 'native'))}; "
                 f"matched {' < '.join(lane_change_order(results, 'highway_env'))}")
    return lines


def _view(result: dict, mode: str) -> dict:
    """A driver's highway-env figures of one mode ("native" or "matched"), flat."""
    return result["native"] if mode == "native" else result


def style_order(results: list[dict], simulator: str, key: str) -> list[str]:
    """Styles sorted by their drivers' mean ``key`` in ``simulator``: "sumo", "highway_env"
    (matched) or "native"."""
    by_style: dict[str, list[float]] = {}
    for r in results:
        stats = r["native"]["highway_env"] if simulator == "native" else r[simulator]
        if r["style"] and stats[key] is not None:
            by_style.setdefault(r["style"], []).append(stats[key])
    return sorted(by_style, key=lambda s: float(np.mean(by_style[s])))


def _format_mode(results: list[dict], mode: str) -> list[str]:
    def rel(a, b):
        return "—" if a is None or b is None or a == 0 else f"{(b - a) / a:+.1%}"

    def fmt(v):
        return "—" if v is None else f"{v:.2f}"

    def rmse(v):
        return "—" if v is None else f"{v:.3g}"

    lines = [f"{'driver':<18} {'avg speed SUMO/hw':>19} {'Δ':>7} {'mean gap SUMO/hw':>18} {'Δ':>7} "
             f"{'distance SUMO/hw':>18} {'Δ':>7} {'replay gap RMSE':>16} {'expert':>9} {'collisions':>10}"]
    for r in results:
        view = _view(r, mode)
        s, h = r["sumo"], view["highway_env"]
        lines.append(
            f"{r['driver_id']:<18} {fmt(s['avg_speed']):>9}/{fmt(h['avg_speed']):<9} {rel(s['avg_speed'], h['avg_speed']):>7} "
            f"{fmt(s['mean_gap']):>8}/{fmt(h['mean_gap']):<9} {rel(s['mean_gap'], h['mean_gap']):>7} "
            f"{fmt(s['total_distance']):>8}/{fmt(h['total_distance']):<9} {rel(s['total_distance'], h['total_distance']):>7} "
            f"{rmse(view['replay_gap_rmse']):>16} {rmse(view['expert_replay_gap_rmse']):>9} {s['collisions']:>4}/{h['collisions']:<5}"
        )
    hw = "native" if mode == "native" else "highway_env"
    for key in ("avg_speed", "mean_gap"):
        lines.append(f"style order by {key}: SUMO {' < '.join(style_order(results, 'sumo', key))}; "
                     f"highway-env {' < '.join(style_order(results, hw, key))}")
    return lines


def format_crosscheck(results: list[dict]) -> str:
    """Both modes' tables, the native one first: it is the cross-simulator figure."""
    hz = next((r["native"].get("simulation_hz") for r in results), None)
    clipped = sum(r["native"]["clipped_commands"] for r in results)
    floored = sum(r["native"]["floored_commands"] for r in results)
    return "\n".join([
        f"SUMO vs highway-env, native (highway-env's own IDMVehicle traffic, kinematics at {hz} Hz and neighbour search; "
        f"the learned driver through ContinuousAction): the cross-simulator figures",
        *_format_mode(results, "native"),
        f"native commands clipped to the action range: {clipped}, floored to stop rather than reverse: {floored}",
        "",
        "control: highway-env matched to SUMO (SUMO's IDM, update order and neighbour rule swapped in; agreement by construction)",
        *_format_mode(results, "matched"),
        *([""] + _format_lane_changes(results) if results and "lane_changes" in results[0] else []),
    ])


def write_crosscheck(results: list[dict], rows: pd.DataFrame, out: str | Path) -> Path:
    """``DIR/crosscheck.json`` and the free episodes of both simulators, ``DIR/episodes.parquet``."""
    from driverstyle.table import write_table

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_table(rows, out / "episodes.parquet")
    atomic_write(out / "crosscheck.json", lambda tmp: tmp.write_text(json.dumps(results, indent=2)))
    return out / "crosscheck.json"
