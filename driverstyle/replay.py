"""Leader replay, the classic car-following test, in SUMO.

For every stretch of a recorded episode that follows one leader, the leader replays its recorded
speeds on a one-lane road (``sumo_scenarios/leader_replay``) and the follower starts from the
recorded speed and gap, driven by a model: the learned policy with the driver's embedding, or an
IDM (SUMO's own, ``carFollowModel="IDM"``). The follower's simulated gap and speed are compared
with the recorded ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from driverstyle.drive import PolicyController
from driverstyle.scenario import load_scenario
from driverstyle.sim.base import run_episode
from driverstyle.sim.sumo import SumoSim
from driverstyle.types import POLICY_VTYPE_IDM, DriverstyleError, IDMParams

REPLAY_SCENARIO = "leader_replay"
LEADER_JUMP = 1.0  # m; a gap that moves this much more than the speeds explain in one step is a new leader
MIN_DURATION = 5.0  # s; shorter stretches with one leader are not replayed


@dataclass(frozen=True)
class Segment:
    """A stretch of one episode behind one leader: the recorded rows, dt apart."""

    driver_id: str
    episode_id: str
    t0: float  # s, time of the first row in the episode
    dt: float  # s
    speed: np.ndarray  # m/s, follower
    gap: np.ndarray  # m
    leader_speed: np.ndarray  # m/s

    @property
    def key(self) -> str:
        return f"{self.episode_id}@{self.t0:g}"


def replay_segments(table: pd.DataFrame, *, min_duration: float = MIN_DURATION, jump: float = LEADER_JUMP) -> list[Segment]:
    """Every stretch of ``table`` (validated) behind one leader lasting at least ``min_duration`` s.

    A stretch ends where the leader is lost (NaN gap) or changes: the gap moves by more than
    ``jump`` m beyond what the two speeds explain over one step (a cut-in or a lane change).
    """
    segments = []
    for (driver, episode), ep in table.groupby(["driver_id", "episode_id"], sort=True):
        t = ep["t"].to_numpy(dtype=float)
        if len(t) < 2:
            continue
        dt = float(np.round(t[1] - t[0], 9))
        v, g, lv = (ep[c].to_numpy(dtype=float) for c in ("speed", "gap", "leader_speed"))
        explained = 0.5 * ((lv[1:] + lv[:-1]) - (v[1:] + v[:-1])) * dt
        broken = ~np.isfinite(g[1:]) | ~np.isfinite(g[:-1]) | (np.abs(np.diff(g) - explained) > jump)
        starts = np.r_[0, np.flatnonzero(broken) + 1]
        ends = np.r_[np.flatnonzero(broken) + 1, len(t)]
        for a, b in zip(starts, ends):
            if not np.isfinite(g[a]) or (b - a - 1) * dt < min_duration - 1e-9:
                continue
            segments.append(Segment(str(driver), str(episode), float(t[a]), dt, v[a:b], g[a:b], lv[a:b]))
    return segments


def leader_replay(
    table: pd.DataFrame,
    *,
    model=None,
    idm: Mapping[str, IDMParams] | None = None,
    progress: bool = True,
) -> pd.DataFrame:
    """Replay every segment of ``table`` with the follower driven by ``model`` (each driver by its
    own embedding) or by ``idm[driver_id]``. Returns one row per replayed step: ``driver_id,
    segment, t, gap, speed`` (simulated), ``obs_gap, obs_speed`` (recorded), ``collision``."""
    if (model is None) == (idm is None):
        raise DriverstyleError("leader replay needs either a model or IDM parameters per driver")
    segments = replay_segments(table)
    if not segments:
        raise DriverstyleError("no episode of the table follows one leader for 5 s or more: nothing to replay")
    scenario = load_scenario(REPLAY_SCENARIO)
    frames = []
    with SumoSim(scenario) as sim:
        for seg in tqdm(segments, desc="leader replay", unit="segment", disable=None if progress else True):
            if abs(seg.dt - scenario.step_length) > 1e-9:
                raise DriverstyleError(f"episode {seg.episode_id}: step {seg.dt} s; leader replay runs at {scenario.step_length} s")
            if model is not None:
                index = np.array([model.driver_index(seg.driver_id)])
                follower = IDMParams.from_columns(model.idm_params[seg.driver_id]) if seg.driver_id in model.idm_params else POLICY_VTYPE_IDM
                controller = PolicyController(model, index)
            else:
                if seg.driver_id not in idm:
                    raise DriverstyleError(f"no IDM parameters for driver {seg.driver_id!r}")
                follower, controller = idm[seg.driver_id], None
            spec = scenario.replay_episode(follower_idm=follower, speed=seg.speed[0], gap=seg.gap[0], leader_speeds=seg.leader_speed)
            rows = run_episode(sim, spec, controller=controller)
            n = len(rows)
            frames.append(pd.DataFrame({
                "driver_id": seg.driver_id, "segment": seg.key, "t": rows["t"].to_numpy() + seg.t0,
                "gap": rows["gap"].to_numpy(), "speed": rows["speed"].to_numpy(),
                "obs_gap": seg.gap[:n], "obs_speed": seg.speed[:n], "collision": rows["collision"].to_numpy(),
            }))
    return pd.concat(frames, ignore_index=True)


def replay_metrics(replayed: pd.DataFrame) -> pd.DataFrame:
    """Per driver: ``segments``, ``spacing_rmse`` (m), ``spacing_nrmse`` = √Σ(s_sim − s_obs)² /
    √Σ s_obs² over all its replayed steps, ``speed_rmse`` (m/s), ``collisions`` (segments)."""
    err_s = replayed["gap"] - replayed["obs_gap"]
    err_v = replayed["speed"] - replayed["obs_speed"]
    frame = replayed.assign(se_s=err_s**2, se_v=err_v**2, obs_s2=replayed["obs_gap"] ** 2)
    g = frame.groupby("driver_id", sort=True)
    out = pd.DataFrame({
        "segments": g["segment"].nunique(),
        "spacing_rmse": np.sqrt(g["se_s"].mean()),
        "spacing_nrmse": np.sqrt(g["se_s"].sum() / g["obs_s2"].sum()),
        "speed_rmse": np.sqrt(g["se_v"].mean()),
        "collisions": frame.groupby(["driver_id", "segment"])["collision"].any().groupby("driver_id").sum().astype(int),
    })
    return out
