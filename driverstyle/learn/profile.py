"""``profile``: a style vector for each new driver of a table, every network weight frozen.

A researcher who records a new driver need not retrain: with θ, ω_style and ω_target fixed, one
vector c per new driver is fitted by the style policy's imitation loss on that driver's rows
(Eq. 3, the β-NLL that trained C) plus, where the model was fine-tuned in closed loop, the same
closed-loop objective on the driver's stretches behind one leader (:mod:`driverstyle.learn.finetune`).
Each vector starts at the centre of the known ones (the "average" driver). The model that comes
out knows the old and the new drivers; ``identify`` can then match a fitted vector to the known
ones, ``evaluate`` and ``drive`` drive the new drivers by their own vectors.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
import torch
from torch import nn

from driverstyle.learn.finetune import FinetuneConfig, ReplayBatch, replay_windows, optimise, replay_loss, replay_row_errors, unroll
from driverstyle.learn.model import StyleBCModel, beta_nll
from driverstyle.learn.observation import features_from_table
from driverstyle.learn.train import driver_styles_of, driver_weights
from driverstyle.segments import replay_segments
from driverstyle.table import validate_table
from driverstyle.types import DriverstyleError

__all__ = ["ProfileConfig", "ProfileResult", "profile"]


@dataclass(frozen=True, kw_only=True)
class ProfileConfig:
    """Hyper-parameters of fitting new drivers' style vectors."""

    steps: int = 60  # Adam steps over all new drivers at once
    lr: float = 0.05  # Adam learning rate of the new vectors
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int) and not isinstance(self.steps, bool) and self.steps >= 1) or not self.lr > 0:
            raise DriverstyleError(f"invalid profile configuration: steps={self.steps!r} (≥ 1), lr={self.lr!r} (> 0)")


@dataclass(frozen=True)
class ProfileResult:
    model: StyleBCModel  # knows the old drivers and the new ones
    profiled: list[str]  # the new drivers, in the order their vectors were appended to C
    skipped: list[str]  # drivers of the table the model already knew (their vectors are kept)


def profile(model: StyleBCModel, table: pd.DataFrame, *, config: ProfileConfig | None = None, progress: bool = False) -> ProfileResult:
    """Fit one style vector per driver of ``table`` (validated) that ``model`` does not know."""
    table = validate_table(table, "the table given to profile()")  # the CLI's checks, for Python callers too
    config = config if config is not None else ProfileConfig()
    if model.algo != "stylebc":
        raise DriverstyleError(f"profile needs a Style BC model (this one is {model.algo}): train it with `driverstyle train TABLE` (--algo stylebc)")
    if model.episode_rows:
        raise DriverstyleError("profile needs a model with one style vector per driver (this one was trained with --styles N)")
    segments = [s for s in replay_segments(table) if abs(s.dt - model.dt) < 1e-9]
    if not segments:
        raise DriverstyleError(f"the table has no stretch that follows one leader for 5 s or more at dt = {model.dt} s: profile needs leaders")
    drivers = sorted(set(table["driver_id"].astype(str)))
    new = [d for d in drivers if not model.knows(d)]
    skipped = [d for d in drivers if model.knows(d)]
    if not new:
        return ProfileResult(model, [], skipped)
    position = {d: i for i, d in enumerate(new)}
    rows = table[table["driver_id"].astype(str).isin(position)]
    net = model.net

    # Eq. 3 on each new driver's rows.
    accel = rows["accel"].to_numpy(dtype=np.float64)
    keep = np.isfinite(accel)
    obs = net.normalise_obs(torch.as_tensor(features_from_table(rows, history=model.config.history)[keep]))
    act = (torch.as_tensor(accel[keep], dtype=torch.float32) - net.act_mean) / net.act_std
    who = torch.as_tensor([position[d] for d in rows["driver_id"].astype(str).to_numpy()[keep]])
    counts = torch.bincount(who, minlength=len(new)).clamp(min=1).to(torch.float32)

    # The closed-loop objective, where the model was trained with one.
    closed = model.finetune_config is not None
    own = [s for s in segments if s.driver_id in position]
    if closed and own:
        ft = FinetuneConfig(**{k: v for k, v in model.finetune_config.items() if k in FinetuneConfig.__dataclass_fields__})
        arrays, which = replay_windows(own, window=ft.window, stride=ft.stride, min_window=ft.min_window)
        batch = ReplayBatch.from_arrays(arrays)
        window_driver = torch.as_tensor([position[own[i].driver_id] for i in which])
    weights = driver_weights(table["driver_id"].astype(str).value_counts().reindex(new).to_numpy(), model.config)

    vectors = nn.Parameter(torch.as_tensor(model.style_vectors.mean(axis=0)).repeat(len(new), 1).clone())
    with torch.no_grad():
        features = net.style.shared(obs)  # θ_style is frozen: compute the shared features once

    def loss_fn() -> torch.Tensor:
        mean, log_std = net.style.styled(features, vectors[who], obs)
        nll = beta_nll(mean, log_std, act, model.config.nll_beta)
        # Every new driver counts alike, whatever its number of rows.
        loss = (torch.zeros(len(new)).index_add(0, who, nll) / counts).mean()
        if closed and own:
            speed, gap = unroll(model, vectors[window_driver], batch)  # the driver's own policy, as in fine-tuning
            loss = ft.nll_weight * loss + replay_loss(*replay_row_errors(speed, gap, batch), batch, ft)
        return loss

    frozen = [p for p in net.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    try:
        optimise([{"params": [vectors], "lr": config.lr}], loss_fn, steps=config.steps, clip=1.0, seed=config.seed, progress="profile" if progress else None)
    finally:
        for p in frozen:
            p.requires_grad_(True)

    grown = copy.deepcopy(net)
    old = grown.style_table.weight.detach()
    grown.style_table = nn.Embedding(len(old) + len(new), old.shape[1])
    grown.style_table.weight.data.copy_(torch.cat([old, vectors.detach()]))
    styles = driver_styles_of(table, new)
    profiled = replace(
        model,
        net=grown,
        driver_ids=[*model.driver_ids, *new],
        driver_rows=np.r_[model.driver_rows, np.arange(len(old), len(old) + len(new))].astype(np.int64),
        driver_styles={**model.driver_styles, **styles},
        driver_weights=np.r_[model.driver_weights, weights],
    )
    return ProfileResult(profiled, new, skipped)
