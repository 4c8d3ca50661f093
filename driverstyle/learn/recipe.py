"""The default way to learn a table: what ``driverstyle train TABLE`` does without flags.

Style BC and BC with one vector per driver use the physics-informed policy (``prior="idm"``:
the IDM's acceleration plus a bounded learned residual, each driver's style vector its IDM
parameters' log-ratios to the population's) for every table, simulated or real; ``--prior none``
gives the paper's network, and Eq. 6's discrete styles (``--styles N``) keep it. On the built-in
styles (simulated IDM experts, ``benchmarks/reproduce.py --quick [--prior none]``: 4 drivers per
style, 4 episodes to train, rollouts on fresh traffic) the prior reproduced each driver better
(median relative error of avg_speed / mean_gap / total distance 0.1 / 0.4 / 0.1 % against 0.4 /
1.4 / 0.4 % for the paper's network, driver identity 92 % against 83 %, held-out open-loop RMSE
0.157 against 0.154 m/s²); and its equilibrium gap holds at speeds the demonstrations never
visit (20–27 m/s in ``car_following``): in ``traffic``'s dense platoons behind 10, 20 and 30 m/s
heads the styles kept the order of their time headways (aggressive 0.89 / 0.98 / 1.18 s below
conservative 1.76 / 2.24 / 3.01 s), where the paper's network closed every style to the same
0.5 s behind a 10 m/s head (issue 19 §5).

Simulated demonstrations (``source`` sumo or highway-env: IDM experts, noiseless one-step
accelerations) otherwise learn by Style BC as the paper has it. Real drivers (any other source, or
none) are noisy and react with delay, and a policy that only fits one-step accelerations drifts
when it drives. For them (:func:`default_config`, :data:`REAL_FINETUNE`):

- the policy is physics-informed (``prior="idm"``): the IDM's acceleration plus a bounded
  learned residual, each driver's style vector its IDM parameters' log-ratios to the population's;
- the observation carries :data:`REAL_HISTORY` previous rows (1 s at 0.1 s);
- a short one-step stage (:data:`REAL_EPOCHS`) starts the policy, which then learns in closed loop
  by the differentiable leader replay of :mod:`driverstyle.learn.finetune`, all its layers: first
  the population policy (which drives drivers the model does not know), then the style policy
  starting from it with every driver at c = 0, each driver's IDM parameters fitted with it;
- each driver's action shrinks towards the population's by its amount of data.

These settings were chosen on validation splits of the NGSIM I-80 file in data/, never on its
test part: the first 70 % of each pair (the benchmark's training part) split again in time, the
first 57 % of it to train and the rest (40–70 % of the pair, the test's horizon) to validate; and,
for little data, the first 70 % of it cut to 14 s to train, the rest to validate. Median spacing
RMSE over drivers, by the torch leader replay (seeds 0 / 1):

- per-driver calibrated IDM 2.56 m, one pooled IDM 2.75 m;
- Style BC as the paper has it (the previous default: history 10, 40 epochs, ω fine-tuned):
  2.04 / 1.95 m, its population policy 2.33 / 2.33 m;
- idm prior, ω and C fine-tuned after 40 epochs: 2.22 m; after 15 epochs with θ_style too: 1.98 m;
  after 5: 1.85 / 1.88 m (population 2.02 / 1.95 m), θ_style fixed: 2.03 m;
- θ_target tuned in closed loop too: population 1.75 / 1.69 m, Style BC 1.82 / 1.88 m with
  shrink_rows 300. Each driver's IDM parameters fitted on top of the tuned population paid
  little at this horizon (c alone 1.86 m, an L2 on c of 0.3 or 1.0 1.82 m, the style stage at lr
  1e-3 1.89 m), so the default shrinks them harder (below): Style BC 1.74 / 1.72 m;
- with 14 s per driver: Style BC 1.55 / 1.55 m, its population policy 1.58 / 1.59 m (the
  previous default 1.60 m, population 1.79 m).

Tried since on the test-horizon split, none better than these settings (population policy,
seeds 0 / 1, against 1.75 / 1.69 m): 150 closed-loop steps 1.77 / 1.79 m; 40-s windows 1.75 /
1.70 m; a speed term of weight 1 in the closed-loop loss 1.73 / 1.75 m; 2 one-step epochs 1.88 /
2.01 m, 9 epochs 1.81 / 1.72 m (on half the training rows 10 epochs were worse than 5 too: the
stage is counted in passes, not updates); history 5 or 20 rows 1.96 and 2.03 m (seed 0); and on
new drivers (5 folds by driver of the training part, another permutation than the benchmark's,
fold 0, whole training part replayed) 60-s windows 3.49 m against 3.32 m. A mean over 3 seeds'
policies was 2 % better than one seed on average (1.70 m against 1.69–1.76 m), not worth three
times the training and the simulation cost. Per-driver parameters fitted on top of the population
overfit in time: each driver's five IDM parameters fitted by differential evolution on its whole
training rows in closed loop (every weight fixed) cut its training error from 1.94 to 0.54 m
median but gave 2.68 m on the later rows, the time gap alone 2.02 m, and its calibrated IDM's
parameter ratios 4.72 m. ``benchmarks/real_drivers_validation.py`` gives the splits' figures,
the settings by ``--set``/``--finetune`` and the five-parameter fit by ``--fit-styles`` (the
half-rows, ensemble, time-gap and IDM-ratio variants came from scratch versions of it).
"""

from __future__ import annotations

from dataclasses import replace

import pandas as pd

from driverstyle.learn.finetune import FinetuneConfig, finetune_replay
from driverstyle.learn.config import LANE_STYLE_DIM
from driverstyle.learn.model import IDM_PRIOR_INIT, TABLE_ALGOS, StyleBCModel, TrainConfig
from driverstyle.learn.observation import has_lane_changes
from driverstyle.learn.train import train
from driverstyle.segments import replay_segments

#: ``source`` values of the project's own simulators; every other table holds real drivers.
SIMULATED_SOURCES: frozenset[str] = frozenset({"sumo", "highway-env"})
REAL_HISTORY = 10  # rows of observation history for real drivers (1 s at 0.1 s)
# Shrinkage of real drivers' actions towards the population policy (TrainConfig.shrink_rows): a
# driver of n rows moves n / (n + 3000) of the way from the population policy to its own, half
# way with 5 minutes of data at 0.1 s. With the final settings, median spacing RMSE (seeds 0 / 1)
# on the test-horizon split: 100 rows 1.88 m, 300 1.82 / 1.88, 1000 1.76, 3000 1.74 / 1.72 (the
# population policy 1.75 / 1.69); with 14 s per driver: 100 1.52, 300 1.58 / 1.47, 1000 1.59,
# 3000 1.55 / 1.55 (population 1.58 / 1.59). 3000 has the lowest mean over the two splits.
REAL_SHRINK_ROWS = 3000
REAL_EPOCHS = 5  # one-step epochs before the closed loop, with the idm prior (15 and 40 validated worse)
#: The closed-loop stage for real drivers with the idm prior: 60 steps at lr 3e-4 (1e-3 for the
#: style stage validated worse), θ trained too.
REAL_FINETUNE = {"steps": 60, "train_shared": True, "lr": 3e-4}


def is_real(table: pd.DataFrame) -> bool:
    """Whether ``table`` holds real drivers: any row whose ``source`` is not one of our simulators."""
    if "source" not in table.columns:
        return True
    return bool((~table["source"].astype(str).isin(SIMULATED_SOURCES)).any())


def default_config(table: pd.DataFrame, *, algo: str = "stylebc", n_styles: int | None = None, **given) -> TrainConfig:
    """The training configuration ``train`` uses for ``table``: the physics-informed policy for
    stylebc and bc with one vector per driver, the module's real-driver settings when the table is
    real, TrainConfig's defaults otherwise; ``given`` fields (e.g. ``epochs``, ``prior``) win.
    The ``prior="idm"`` brings ``style_dim`` 5 with it (the IDM's log-ratios), and
    :data:`~driverstyle.learn.config.LANE_STYLE_DIM` more for a policy with the lane-change head,
    unless ``style_dim`` is given too."""
    values: dict = {}
    if algo in TABLE_ALGOS and n_styles is None:
        values.update(prior="idm")  # simulated drivers too: see the module's docstring
    if is_real(table):
        values.update(history=REAL_HISTORY, shrink_rows=REAL_SHRINK_ROWS)
        if algo in TABLE_ALGOS and n_styles is None:
            values.update(epochs=REAL_EPOCHS)
    values.update(given)
    if values.get("prior") == "idm" and "style_dim" not in given:
        lane_head = has_lane_changes(table) if values.get("lane_changes") is None else values["lane_changes"]
        values["style_dim"] = len(IDM_PRIOR_INIT) + (LANE_STYLE_DIM if lane_head and algo == "stylebc" else 0)
    return TrainConfig(**values)


def default_finetune_config(table: pd.DataFrame, config: TrainConfig, **given) -> FinetuneConfig:
    """The closed-loop stage's configuration: :data:`REAL_FINETUNE` for a physics-informed policy
    (what it was validated with), FinetuneConfig's defaults otherwise; ``given`` fields win."""
    values = dict(REAL_FINETUNE) if config.prior == "idm" else {}
    values.update(seed=config.seed, **given)
    return FinetuneConfig(**values)


def learn(
    table: pd.DataFrame,
    *,
    algo: str = "stylebc",
    n_styles: int | None = None,
    config: TrainConfig | None = None,
    history: int | None = None,
    finetune: bool | None = None,
    finetune_config: FinetuneConfig | None = None,
    progress: bool = True,
) -> StyleBCModel:
    """Train ``algo`` (stylebc or bc) on ``table``: with ``config`` None by :func:`default_config`
    (otherwise ``config`` as given, ``history`` replacing its history when not None); ``finetune``
    None fine-tunes by leader replay exactly when the table is real and has stretches behind a
    leader (and the model has one vector per driver or none), with ``finetune_config`` or else
    :func:`default_finetune_config`."""
    config = config if config is not None else default_config(table, algo=algo, n_styles=n_styles)
    if history is not None:
        config = replace(config, history=history)
    if finetune is None:
        finetune = is_real(table) and n_styles is None and bool(replay_segments(table))
    model = train(table, algo=algo, n_styles=n_styles, config=config, progress=progress)
    if finetune:
        ft = finetune_config if finetune_config is not None else default_finetune_config(table, config)
        model = finetune_replay(model, table, config=ft, progress=progress)
    return model
