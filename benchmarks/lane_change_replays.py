"""How precisely a few episodes measure one learned driver's lane-change rate, in SUMO and in
native highway-env (issue 20, "The same driver in highway-env").

Drives ``--driver``'s ``--episodes`` free episodes of ``crosscheck --scenario lane_changing``
(the same traffic seeds from ``--seed``) ``--replays`` times in each simulator, every replay
with other lane-change draws (the controller's ``lane_rng`` seeded by the episode and the
replay), and prints per simulator, per episode: the mean number of changes counted ± its
standard error, the mean expected requests (``PolicyController.expected_lane_changes``), the
spread (standard deviation) of both over the episodes and replays, and their correlation. The
mean count and the mean expected requests estimate one number (the expected requests are the
count's compensator); the spread says how far a run of ``--episodes`` episodes can land from it.

    python benchmarks/lane_change_replays.py --model lc_model.pt [--driver aggressive_00]
                                             [--episodes 8] [--replays 5] [--seed 1000]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def replays(model, driver: str, simulator, *, episodes: int, replays: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(changes counted, expected requests) per episode and replay, in ``simulator`` (a class)."""
    from driverstyle.drive import checked_scenario, episode_controller, rollout_episodes
    from driverstyle.sim.base import run_episode

    sc, duration = checked_scenario(model, "lane_changing", 60.0, episodes, 1)
    index = model.lookup([driver])
    specs = list(rollout_episodes(model, [driver], sc, episodes=episodes, duration=duration, seed=seed))
    counted, expected = [], []
    with simulator(sc) as sim:
        for replay in range(replays):
            for _, _, ep_seed, _, spec in specs:
                controller = episode_controller(model, index, ep_seed, replay=replay)
                rows = run_episode(sim, spec, controller=controller)
                counted.append(int((rows["lane_change"].fillna(0) != 0).sum()))
                expected.append(controller.expected_lane_changes)
    return np.array(counted, dtype=float), np.array(expected)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a model with the lane-change head (train on a lane_changing table)")
    ap.add_argument("--driver", default="aggressive_00")
    ap.add_argument("--episodes", type=int, default=8, help="free episodes of 60 s (crosscheck's traffic seeds)")
    ap.add_argument("--replays", type=int, default=5, help="replays of each episode with other lane-change draws")
    ap.add_argument("--seed", type=int, default=1000, help="seed of the free episodes, as lane_changes_highway.py's")
    args = ap.parse_args()

    from driverstyle.learn.model import load
    from driverstyle.sim.highway import NativeHighwaySim
    from driverstyle.sim.sumo import SumoSim

    model = load(args.model)
    print(f"{args.driver}: {args.episodes} episodes x {args.replays} replays with other lane-change draws, per episode:")
    for sim in (SumoSim, NativeHighwaySim):
        counted, expected = replays(model, args.driver, sim, episodes=args.episodes, replays=args.replays, seed=args.seed)
        print(f"{sim.name:<20} changes {counted.mean():.2f} ± {counted.std() / np.sqrt(len(counted)):.2f}, expected requests "
              f"{expected.mean():.2f}; spread (sd) {counted.std():.2f} counted, {expected.std():.2f} expected; "
              f"correlation {np.corrcoef(counted, expected)[0, 1]:.2f} ({len(counted)} runs)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
