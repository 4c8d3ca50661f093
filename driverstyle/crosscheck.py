"""``crosscheck``: does a learned driver behave the same in highway-env as in SUMO?

For each driver: (a) leader replay, the same scripted leader in both simulators, the follower
being the learned policy with that driver's embedding and, where the model knows them, the
driver's true IDM parameters (the expert); (b) free ``car_following`` episodes in both
simulators from the same seeded initial conditions. Writes ``DIR/crosscheck.json`` (format: docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from driverstyle.drive import PolicyController, checked_scenario, choose_drivers, rollout_episodes
from driverstyle.metrics import group_stats
from driverstyle.scenario import DEFAULT_SCENARIO, load_scenario
from driverstyle.sim.base import run_episode
from driverstyle.sim.highway import HighwaySim
from driverstyle.sim.sumo import SumoSim
from driverstyle.table import atomic_write
from driverstyle.types import POLICY_VTYPE_IDM, DriverstyleError, IDMParams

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


def _replay_gap_rmse(scenario, spec, controller_factory) -> float:
    """Follower gap RMSE (m) between SUMO and highway-env on the same leader replay."""
    gaps = []
    for sim_class in (SumoSim, HighwaySim):
        with sim_class(scenario) as sim:
            controller = controller_factory()
            gaps.append(run_episode(sim, spec, controller=controller)["gap"].to_numpy())
    n = min(map(len, gaps))
    return float(np.sqrt(np.mean((gaps[0][:n] - gaps[1][:n]) ** 2)))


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
    """Per driver: both simulators' stats and the replay gap RMSEs; and all free-episode rows."""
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
        rows_by_sim = {}
        for sim_class in (SumoSim, HighwaySim):
            with sim_class(sc) as sim:
                parts = []
                for _, k, ep_seed, _, spec in rollout_episodes(model, [driver_id], sc, episodes=episodes, duration=duration, seed=seed):
                    rows = run_episode(sim, spec, controller=PolicyController(model, index))
                    parts.append(rows.assign(driver_id=driver_id, episode_id=f"{driver_id}/ep{k:03d}/{sim.name}", source=sim.name,
                                             style=model.driver_styles.get(driver_id) or ""))
                rows_by_sim[sim.name] = pd.concat(parts, ignore_index=True).drop(columns="vehicle")
        frames += list(rows_by_sim.values())

        rng = np.random.default_rng([seed, index[0], 0x5245504C])
        leader = scripted_leader(REPLAY_DURATION, replay_sc.step_length, rng)
        truth = model.idm_params.get(driver_id)
        follower = IDMParams.from_columns(truth) if truth else POLICY_VTYPE_IDM
        spec = replay_sc.replay_episode(follower_idm=follower, speed=leader[0], gap=30.0, leader_speeds=leader, seed=seed)
        replay = _replay_gap_rmse(replay_sc, spec, lambda: PolicyController(model, index))
        expert = _replay_gap_rmse(replay_sc, spec, lambda: None) if truth else None
        stats = {name: group_stats(rows, by="driver")[0] for name, rows in rows_by_sim.items()}
        results.append({
            "driver_id": driver_id,
            "style": model.driver_styles.get(driver_id),
            "sumo": stats["sumo"],
            "highway_env": stats["highway-env"],
            "replay_gap_rmse": replay,
            "expert_replay_gap_rmse": expert,
        })
        bar.update()
    bar.close()
    return results, pd.concat(frames, ignore_index=True)


def style_order(results: list[dict], simulator: str, key: str) -> list[str]:
    """Styles sorted by their drivers' mean ``key`` in ``simulator`` ("sumo" or "highway_env")."""
    by_style: dict[str, list[float]] = {}
    for r in results:
        if r["style"] and r[simulator][key] is not None:
            by_style.setdefault(r["style"], []).append(r[simulator][key])
    return sorted(by_style, key=lambda s: float(np.mean(by_style[s])))


def format_crosscheck(results: list[dict]) -> str:
    def rel(a, b):
        return "—" if a is None or b is None or a == 0 else f"{(b - a) / a:+.1%}"

    lines = [f"{'driver':<18} {'avg speed SUMO/hw':>19} {'Δ':>7} {'mean gap SUMO/hw':>18} {'Δ':>7} "
             f"{'distance SUMO/hw':>18} {'Δ':>7} {'replay gap RMSE':>16} {'expert':>7} {'collisions':>10}"]
    for r in results:
        s, h = r["sumo"], r["highway_env"]
        expert = "—" if r["expert_replay_gap_rmse"] is None else f"{r['expert_replay_gap_rmse']:.3f}"
        fmt = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
        lines.append(
            f"{r['driver_id']:<18} {fmt(s['avg_speed']):>9}/{fmt(h['avg_speed']):<9} {rel(s['avg_speed'], h['avg_speed']):>7} "
            f"{fmt(s['mean_gap']):>8}/{fmt(h['mean_gap']):<9} {rel(s['mean_gap'], h['mean_gap']):>7} "
            f"{fmt(s['total_distance']):>8}/{fmt(h['total_distance']):<9} {rel(s['total_distance'], h['total_distance']):>7} "
            f"{r['replay_gap_rmse']:>16.3f} {expert:>7} {s['collisions']:>4}/{h['collisions']:<5}"
        )
    for key in ("avg_speed", "mean_gap"):
        lines.append(f"style order by {key}: SUMO {' < '.join(style_order(results, 'sumo', key))}; "
                     f"highway-env {' < '.join(style_order(results, 'highway_env', key))}")
    return "\n".join(lines)


def write_crosscheck(results: list[dict], rows: pd.DataFrame, out: str | Path) -> Path:
    """``DIR/crosscheck.json`` and the free episodes of both simulators, ``DIR/episodes.parquet``."""
    from driverstyle.table import write_table

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_table(rows, out / "episodes.parquet")
    atomic_write(out / "crosscheck.json", lambda tmp: tmp.write_text(json.dumps(results, indent=2)))
    return out / "crosscheck.json"
