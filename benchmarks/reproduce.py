"""Style reproduction: does Style BC drive like each driver it learned, where BC drives like none?

1. generate 3 built-in styles × 4 drivers × 5 episodes × 20 s (seed 0);
2. train Style BC and BC (seed 0) on the first 4 episodes of every driver (the 5th is held out
   for the open-loop accel RMSE);
3. for each driver, 10 rollouts on fresh seeds with Style BC (its embedding), with BC, and with
   the driver's own expert IDM on the same seeds;
4. print per-driver relative errors of avg_speed, mean_gap and total_distance against the
   expert, styles reproduced, driver-level identity, collisions, held-out open-loop accel RMSE,
   training time and throughput; then the unsupervised check (``--styles 3``, driver ids
   withheld: purity and NMI of Eq. 6's choice against the true style); then the cost of driving
   20 vehicles of one simulation by the policy against SUMO driving them.

With ``--algos stylebc,bc,gail,infogail`` GAIL and InfoGAIL (BC start, PPO in SUMO, ``--env-steps``
each) join, and the paper's comparison table (its Table 1 / Figure 5) is printed for all.

    python benchmarks/reproduce.py [--algos stylebc,bc] [--env-steps 200000] [--episodes 10] [--quick]
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np
import pandas as pd

from driverstyle.drive import PolicyController, _with_controlled, drive, drive_experts
from driverstyle.envs import CarFollowingEnv
from driverstyle.generate import generate
from driverstyle.learn.gail import AdversarialConfig, train_adversarial
from driverstyle.learn.model import ADVERSARIAL_ALGOS, ALGOS, TABLE_ALGOS, TrainConfig
from driverstyle.learn.train import accel_rmse_per_driver, train
from driverstyle.metrics import STAT_KEYS, episode_stats
from driverstyle.scenario import load_scenario
from driverstyle.sim.base import run_episode
from driverstyle.sim.sumo import SumoSim

FEATURES = ["avg_speed", "mean_gap"]
ENV_STEPS = 200_000  # GAIL/InfoGAIL budget each: ~5 min of SUMO on one core


def relative_errors(clone: pd.DataFrame, expert: pd.DataFrame) -> pd.DataFrame:
    """Per driver: |mean over its rollouts − expert's mean| / expert's mean, for each statistic."""
    c = episode_stats(clone).groupby("driver_id")[list(STAT_KEYS)].mean()
    e = episode_stats(expert).groupby("driver_id")[list(STAT_KEYS)].mean()
    return ((c - e).abs() / e).loc[e.index]


def styles_reproduced(clone: pd.DataFrame, expert: pd.DataFrame) -> dict[str, float]:
    """Per style: the share of its drivers' rollouts nearest (standardised avg_speed, mean_gap)
    to that style's expert mean; a style counts as reproduced above one half."""
    ex = episode_stats(expert)
    scale = ex[FEATURES].std()
    means = ex.groupby("style")[FEATURES].mean()
    cl = episode_stats(clone).dropna(subset=FEATURES)
    d = ((cl[FEATURES].to_numpy()[:, None, :] - means.to_numpy()[None]) / scale.to_numpy()) ** 2
    nearest = means.index.to_numpy()[d.sum(axis=2).argmin(axis=1)]
    return {s: float(np.mean(nearest[cl["style"].to_numpy() == s] == s)) for s in means.index}


def identity(clone: pd.DataFrame, expert: pd.DataFrame) -> float:
    """Share of drivers whose mean rollout lies nearest to their own expert's mean among all."""
    ex = episode_stats(expert)
    scale = ex[FEATURES].std()
    e = ex.groupby("driver_id")[FEATURES].mean()
    c = episode_stats(clone).groupby("driver_id")[FEATURES].mean().loc[e.index]
    d = ((c.to_numpy()[:, None, :] - e.to_numpy()[None]) / scale.to_numpy()) ** 2
    return float(np.mean(e.index.to_numpy()[d.sum(axis=2).argmin(axis=1)] == e.index.to_numpy()))


def purity_and_nmi(labels: np.ndarray, clusters: np.ndarray) -> tuple[float, float]:
    """Purity (best relabelling, greedy per cluster) and normalised mutual information."""
    purity = sum(Counter(labels[clusters == c]).most_common(1)[0][1] for c in np.unique(clusters)) / len(labels)
    joint = pd.crosstab(labels, clusters).to_numpy() / len(labels)
    pl, pc = joint.sum(1), joint.sum(0)
    nz = joint > 0
    mi = (joint[nz] * np.log(joint[nz] / np.outer(pl, pc)[nz])).sum()
    h = lambda p: -(p[p > 0] * np.log(p[p > 0])).sum()  # noqa: E731
    return float(purity), float(mi / max(np.sqrt(h(pl) * h(pc)), 1e-12))


def drive_cost(model, n_vehicles: int = 20, duration: float = 20.0, repeats: int = 3) -> tuple[float, float]:
    """Median wall time (s) of one simulation with ``n_vehicles`` policy-driven vs SUMO-driven."""
    sc = load_scenario()
    spec = sc.sample_episode(np.random.default_rng(123), ego_idm=load_idm(model), duration=duration, seed=123)
    spec, tracked = _with_controlled(spec, spec.ego.idm, n_vehicles)
    index = np.arange(len(tracked)) % len(model.driver_ids)
    t_policy, t_sumo = [], []
    with SumoSim(sc) as sim:
        for _ in range(repeats):
            t0 = time.perf_counter()
            run_episode(sim, spec, tracked=tracked)
            t_sumo.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            run_episode(sim, spec, tracked=tracked, controller=PolicyController(model, index))
            t_policy.append(time.perf_counter() - t0)
    return float(np.median(t_policy)), float(np.median(t_sumo))


def load_idm(model):
    from driverstyle.types import IDMParams

    return IDMParams.from_columns(next(iter(model.idm_params.values())))


def paper_table(results: dict, expert: pd.DataFrame) -> str:
    """The paper's Table 1 / Figure 5 comparison: styles reproduced, per-style final avg_speed and
    mean_gap of the rollouts (the experts' first), collisions, training time, environment steps."""
    styles = sorted(episode_stats(expert)["style"].unique())
    rows = {"expert (IDM)": {**per_style(expert, styles), "styles": "—", "collisions": "—", "train s": "—", "env steps": "—"}}
    for algo, r in results.items():
        rows[algo] = {**per_style(r["table"], styles), "styles": f"{sum(v > 0.5 for v in r['styles'].values())}/{len(styles)}",
                      "collisions": f"{r['collisions']}/{r['rollouts']}", "train s": f"{r['seconds']:.0f}", "env steps": f"{r['env_steps']:,}"}
    frame = pd.DataFrame(rows).T[["styles", *[f"{s} {k}" for s in styles for k in ("speed", "gap")], "collisions", "train s", "env steps"]]
    return frame.to_string()


def per_style(table: pd.DataFrame, styles: list[str]) -> dict[str, str]:
    """Mean avg_speed (m/s) and mean_gap (m) over each style's episodes."""
    st = episode_stats(table).groupby("style")[FEATURES].mean()
    out = {}
    for s in styles:
        out[f"{s} speed"] = f"{st.loc[s, 'avg_speed']:.2f}" if s in st.index else "—"
        out[f"{s} gap"] = f"{st.loc[s, 'mean_gap']:.1f}" if s in st.index else "—"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10, help="rollouts per driver")
    ap.add_argument("--epochs", type=int, default=None, help="override TrainConfig.epochs")
    ap.add_argument("--algos", default="stylebc,bc", help=f"comma-separated, of: {', '.join(ALGOS)}")
    ap.add_argument("--env-steps", type=int, default=ENV_STEPS, help="gail, infogail: environment-step budget each")
    ap.add_argument("--adversarial-seed", type=int, default=0, help="gail, infogail: seed of their traffic, codes and action noise")
    ap.add_argument("--quick", action="store_true", help="3 rollouts per driver, skip the unsupervised run")
    ap.add_argument("--prior", choices=("none", "idm"), default="none",
                    help="stylebc, bc: the paper's network (none, default) or the physics-informed policy (idm)")
    args = ap.parse_args()
    algos = list(dict.fromkeys(a.strip() for a in args.algos.split(",") if a.strip()))  # in order, once each
    unknown = [a for a in algos if a not in ALGOS]
    if unknown or not algos:
        ap.error(f"--algos: unknown {', '.join(unknown) or '(none given)'}; choose from {', '.join(ALGOS)}")
    n_roll = 3 if args.quick else args.episodes

    demos = generate(drivers_per_style=4, episodes=5, duration=20.0, seed=0, progress=False).table
    ep_number = demos["episode_id"].str.extract(r"ep(\d+)$")[0].astype(int)
    fit, held = demos[ep_number < 4], demos[ep_number == 4]
    prior = {"prior": "idm", "style_dim": 5} if args.prior == "idm" else {}
    config = TrainConfig(seed=0, **prior) if args.epochs is None else TrainConfig(seed=0, epochs=args.epochs, **prior)

    models, runs, env_steps = {}, {a: [] for a in algos}, dict.fromkeys(algos, 0)
    table_algos = [a for a in algos if a in TABLE_ALGOS]
    for repeat in range(3 if table_algos else 0):  # alternating, medians: the machine's load moves
        for algo in table_algos:
            t0 = time.perf_counter()
            model = train(fit, algo=algo, config=config, progress=False)
            runs[algo].append(time.perf_counter() - t0)
            models.setdefault(algo, model)
    for algo in algos:
        if algo in ADVERSARIAL_ALGOS:  # once: minutes each
            with CarFollowingEnv() as env:  # car_following, 20-s episodes
                result = train_adversarial(fit, algo=algo, env=env, config=config,
                                           adversarial=AdversarialConfig(env_steps=args.env_steps, seed=args.adversarial_seed), progress=False)
            models[algo], runs[algo], env_steps[algo] = result.model, [result.seconds], result.env_steps
    times = {algo: float(np.median(r)) for algo, r in runs.items()}
    drivers = models[algos[0]].driver_ids
    expert = drive_experts(models[algos[0]], drivers, episodes=n_roll, seed=1000)
    print(f"demonstrations: {demos['episode_id'].nunique()} episodes, {len(fit)} rows to train, {len(held)} held out; "
          f"rollouts: {n_roll} per driver on seeds from 1000")
    results = {}
    for algo in algos:
        model = models[algo]
        rollouts = drive(model, all_drivers=True, episodes=n_roll, seed=1000, progress=False)
        rel = relative_errors(rollouts.table, expert.table)
        rmse = accel_rmse_per_driver(model, held)
        results[algo] = dict(
            table=rollouts.table, rel=rel, styles=styles_reproduced(rollouts.table, expert.table), identity=identity(rollouts.table, expert.table),
            collisions=rollouts.collisions, rollouts=rollouts.table["episode_id"].nunique(),
            rmse=float(np.sqrt(np.mean(np.square(list(rmse.values()))))), seconds=times[algo], env_steps=env_steps[algo],
        )

    if {"stylebc", "bc"} <= set(algos):
        rel_s, rel_b = results["stylebc"]["rel"], results["bc"]["rel"]
        print("\nper-driver relative error against the expert (Style BC | BC)")
        print(f"{'driver':<18}" + "".join(f"{k:>24}" for k in STAT_KEYS))
        for d in rel_s.index:
            print(f"{d:<18}" + "".join(f"{rel_s.loc[d, k]:>13.1%} | {rel_b.loc[d, k]:>7.1%}" for k in STAT_KEYS))
        print(f"{'median':<18}" + "".join(f"{rel_s[k].median():>13.1%} | {rel_b[k].median():>7.1%}" for k in STAT_KEYS)
              + "   (targets: 3%, 10%, 3%)")
    for algo in algos:
        r = results[algo]
        n_styles = sum(v > 0.5 for v in r["styles"].values())
        shares = ", ".join(f"{s} {v:.0%}" for s, v in r["styles"].items())
        rate = f"{len(fit) * config.epochs / times[algo]:.0f} rows/s" if algo in table_algos else f"{r['env_steps']:,} environment steps"
        print(f"\n{algo}: styles reproduced {n_styles}/{len(r['styles'])} ({shares}); driver identity {r['identity']:.0%}; "
              f"collisions {r['collisions']} in {r['rollouts']} rollouts; held-out open-loop accel RMSE {r['rmse']:.4f} m/s²; "
              f"training {times[algo]:.1f} s{', median of 3' if algo in table_algos else ''} ({rate})")
    print("\nthe paper's comparison (Table 1 / Figure 5) on the built-in three styles; per style: mean avg_speed m/s, mean_gap m of the rollouts")
    print(paper_table(results, expert.table))
    if {"stylebc", "bc"} <= set(algos):
        print(f"\nopen-loop RMSE ratio Style BC / BC: {results['stylebc']['rmse'] / results['bc']['rmse']:.2f} (target <= 0.6)")
        print(f"training throughput ratio Style BC / BC: {times['bc'] / times['stylebc']:.2f} (target >= 0.5)")
    if "stylebc" not in algos:
        return

    if not args.quick:
        anonymous = demos.assign(driver_id="anonymous")  # driver ids withheld
        model = train(anonymous, n_styles=3, config=config, progress=False)
        chosen = model.select_styles(anonymous)
        truth = demos.groupby("episode_id")["style"].first()
        labels = truth.loc[chosen.index.get_level_values("episode_id")].to_numpy()
        purity, nmi = purity_and_nmi(labels, chosen.to_numpy())
        print(f"\nunsupervised --styles 3: purity {purity:.0%}, NMI {nmi:.2f} over {len(labels)} episodes (target purity >= 90%)")

    t_policy, t_sumo = drive_cost(models["stylebc"])
    print(f"\ndrive 20 vehicles of one simulation: policy {t_policy:.2f} s vs SUMO {t_sumo:.2f} s: "
          f"{t_policy / t_sumo:.2f}x (target <= 2x)")


if __name__ == "__main__":
    main()
