"""The default way to learn a table: what ``driverstyle train TABLE`` does without flags.

Simulated demonstrations (``source`` sumo or highway-env: IDM experts, noiseless one-step
accelerations) learn by Style BC as the paper has it. Real drivers (any other source, or none)
are noisy and react with delay, and a policy that only fits one-step accelerations drifts when it
drives: for them the observation carries :data:`REAL_HISTORY` previous rows (1 s at 0.1 s), the
policy is then fine-tuned in closed loop by the differentiable leader replay of
:mod:`driverstyle.learn.finetune` (the population policy too, which drives drivers the model does
not know), and each driver's action shrinks towards the population's by its amount of data. These settings were chosen on a validation split of the NGSIM I-80 file in data/ (first
70 % of each pair's first 70 % to train, the rest of the first 70 % to validate), never on its
test part.
"""

from __future__ import annotations

from dataclasses import replace

import pandas as pd

from driverstyle.learn.finetune import FinetuneConfig, finetune_replay
from driverstyle.learn.model import StyleBCModel, TrainConfig
from driverstyle.learn.train import train
from driverstyle.segments import replay_segments

#: ``source`` values of the project's own simulators; every other table holds real drivers.
SIMULATED_SOURCES: frozenset[str] = frozenset({"sumo", "highway-env"})
REAL_HISTORY = 10  # rows of observation history for real drivers (1 s at 0.1 s)
# Shrinkage of real drivers' actions towards the population policy (TrainConfig.shrink_rows): a
# driver of n rows moves n / (n + 100) of the way from the population policy to its own. On the
# validation split it was as good as none with 15–50 s per driver and better with 14 s (n0 of
# 0, 50, 100, 200 rows tried, 2 seeds each).
REAL_SHRINK_ROWS = 100


def is_real(table: pd.DataFrame) -> bool:
    """Whether ``table`` holds real drivers: any row whose ``source`` is not one of our simulators."""
    if "source" not in table.columns:
        return True
    return bool((~table["source"].astype(str).isin(SIMULATED_SOURCES)).any())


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
    """Train ``algo`` (stylebc or bc) on ``table`` with the defaults above: ``history`` None takes
    :data:`REAL_HISTORY` for real drivers (``config.history`` otherwise), ``finetune`` None
    fine-tunes by leader replay exactly when the table is real and has stretches behind a leader
    (and the model has one vector per driver or none); real drivers' actions shrink towards the
    population policy by :data:`REAL_SHRINK_ROWS` unless ``config.shrink_rows`` is set."""
    config = config if config is not None else TrainConfig()
    real = is_real(table)
    if history is None:
        history = REAL_HISTORY if real else config.history
    config = replace(config, history=history)
    if real and config.shrink_rows == 0:
        config = replace(config, shrink_rows=REAL_SHRINK_ROWS)
    if finetune is None:
        finetune = real and n_styles is None and bool(replay_segments(table))
    model = train(table, algo=algo, n_styles=n_styles, config=config, progress=progress)
    if finetune:
        ft = finetune_config if finetune_config is not None else FinetuneConfig(seed=config.seed)
        model = finetune_replay(model, table, config=ft, progress=progress)
    return model
