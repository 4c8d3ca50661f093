"""``profile``: a style vector for each new driver of a table, every network weight frozen.

A researcher who records a new driver need not retrain: with θ, ω_style and ω_target fixed, one
vector c per new driver is fitted by the style policy's imitation loss on that driver's rows
(Eq. 3, the β-NLL that trained C) plus, where the model was fine-tuned in closed loop, the same
closed-loop objective on the driver's stretches behind one leader (:mod:`driverstyle.learn.finetune`).
Each vector starts at the centre of the known ones (the "average" driver) and is fitted on its
driver's data alone, so drivers are profiled in parallel (local processes or Ray) with the same result. The model that comes
out knows the old and the new drivers; ``identify`` can then match a fitted vector to the known
ones, ``evaluate`` and ``drive`` drive the new drivers by their own vectors.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
import torch
from torch import nn

from driverstyle.learn.finetune import FinetuneConfig, ReplayBatch, replay_loss, replay_row_errors, replay_windows, unroll
from driverstyle.learn.inference import one_thread
from driverstyle.learn.model import StyleBCModel, beta_nll
from driverstyle.learn.observation import features_from_table
from driverstyle.learn.train import driver_styles_of, driver_weights
from driverstyle.segments import replay_segments
from driverstyle.table import validate_table
from driverstyle.types import DriversFailedError, DriverstyleError

__all__ = ["ProfileConfig", "ProfileResult", "profile"]


@dataclass(frozen=True, kw_only=True)
class ProfileConfig:
    """Hyper-parameters of fitting new drivers' style vectors."""

    steps: int = 60  # Adam steps per new driver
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


@dataclass(frozen=True)
class _Shared:
    """What every driver's task reads: the model, the new drivers' rows (sorted by driver, with
    each driver's row range) and stretches, the configuration."""

    model: StyleBCModel
    rows: pd.DataFrame
    ranges: dict[str, tuple[int, int]]  # driver → [start, stop) of its rows in ``rows``
    segments: dict[str, list]  # driver → its stretches behind one leader
    config: ProfileConfig
    chunks: list[tuple[str, ...]] = ()  # the drivers of each task


#: New drivers per task: their closed-loop unrolls run batched (the unroll's cost is per step, not
#: per driver), each driver's optimisation its own.
CHUNK = 32


def profile(
    model: StyleBCModel,
    table: pd.DataFrame,
    *,
    config: ProfileConfig | None = None,
    progress: bool = False,
    workers: int = 1,
    ray: str | None = None,
) -> ProfileResult:
    """Fit one style vector per driver of ``table`` (validated) that ``model`` does not know.

    Each new driver's vector is fitted on its own rows and stretches alone (so it does not
    depend on which other drivers the table holds), the drivers on ``workers`` local processes or
    on Ray (``ray``: ``"local"``, ``"auto"`` or an address, :mod:`driverstyle.parallel`), with the
    same result either way. A driver that fails after a retry is named in a
    :class:`~driverstyle.types.DriversFailedError` whose ``results`` is the model grown by every
    other new driver.
    """
    from driverstyle.parallel import map_keys  # the distribution layer, above learn/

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
    ids = table["driver_id"].astype(str)
    # Sorted by driver (stable: each driver's rows keep their order), so a driver's rows are one slice.
    rows = table[ids.isin(set(new))].assign(_driver=ids).sort_values("_driver", kind="stable").drop(columns="_driver").reset_index(drop=True)
    sorted_ids = rows["driver_id"].astype(str).to_numpy()
    starts = np.searchsorted(sorted_ids, new, side="left")
    stops = np.searchsorted(sorted_ids, new, side="right")
    by_driver: dict[str, list] = {d: [] for d in new}
    for s in segments:
        if s.driver_id in by_driver:
            by_driver[s.driver_id].append(s)
    shared = _Shared(model=model, rows=rows, ranges={d: (int(a), int(b)) for d, a, b in zip(new, starts, stops)},
                     segments=by_driver, config=config)
    # Tasks of CHUNK drivers (consecutive in sorted order: the same chunks on any backend and
    # worker count), each driver's loss, gradient clip and best step its own: a chunk batches its
    # drivers' closed-loop unrolls (one unroll costs about what one driver's does) without
    # coupling them.
    chunks = [tuple(new[i : i + CHUNK]) for i in range(0, len(new), CHUNK)]
    # Longest chunks first: the last task to finish is a short one (results do not depend on the order).
    order = sorted(range(len(chunks)), key=lambda c: -sum(shared.ranges[d][1] - shared.ranges[d][0] for d in chunks[c]))
    done, failed = map_keys(_profile_chunk, order, shared=replace(shared, chunks=chunks), workers=max(1, min(workers, len(chunks))),
                            ray=ray, desc=f"profile ({CHUNK} drivers a task)", progress=progress)
    vectors = {d: v for got in done.values() for d, v in got.items()}
    errors = {d: failed[c] for c in failed for d in chunks[c]}
    fitted = [d for d in new if d in vectors]
    grown = _grown(model, table, fitted, [vectors[d] for d in fitted])
    if errors:
        raise DriversFailedError("profile", errors, ProfileResult(grown, fitted, skipped))
    return ProfileResult(grown, fitted, skipped)


def _profile_chunk(shared: "_Shared", chunk: int) -> dict[str, np.ndarray]:
    """The style vectors of one chunk of new drivers: per driver, Eq. 3 on its rows plus, where
    the model was fine-tuned in closed loop, the closed-loop objective on its stretches; every
    network weight frozen. The loss is the sum of the drivers' own losses, each driver's gradient
    is clipped alone and each keeps its own best step, so a vector depends on its driver's data
    only (Adam is per element)."""
    model, config = shared.model, shared.config
    drivers = shared.chunks[chunk]
    k = len(drivers)
    rows = pd.concat([shared.rows.iloc[slice(*shared.ranges[d])] for d in drivers])
    who_rows = np.concatenate([np.full(shared.ranges[d][1] - shared.ranges[d][0], i) for i, d in enumerate(drivers)])
    net = model.net

    accel = rows["accel"].to_numpy(dtype=np.float64)
    keep = np.isfinite(accel)
    obs = net.normalise_obs(torch.as_tensor(features_from_table(rows, history=model.config.history)[keep]))
    act = (torch.as_tensor(accel[keep], dtype=torch.float32) - net.act_mean) / net.act_std
    who = torch.as_tensor(who_rows[keep])
    counts = torch.bincount(who, minlength=k).clamp(min=1).to(torch.float32)

    own = [s for d in drivers for s in shared.segments[d]]
    closed = model.finetune_config is not None and bool(own)
    if closed:
        ft = FinetuneConfig(**{f: v for f, v in model.finetune_config.items() if f in FinetuneConfig.__dataclass_fields__})
        arrays, which = replay_windows(own, window=ft.window, stride=ft.stride, min_window=ft.min_window)
        batch = ReplayBatch.from_arrays(arrays)
        position = {d: i for i, d in enumerate(drivers)}
        window_driver = torch.as_tensor([position[own[i].driver_id] for i in which])
        windows_of = [torch.nonzero(window_driver == i).flatten() for i in range(k)]

    vectors = nn.Parameter(torch.as_tensor(model.style_vectors.mean(axis=0)).repeat(k, 1).clone())
    with torch.no_grad():
        features = net.style.shared(obs)  # θ_style is frozen: compute the shared features once

    def losses() -> torch.Tensor:
        mean, log_std = net.style.styled(features, vectors[who], obs)
        nll = torch.zeros(k).index_add(0, who, beta_nll(mean, log_std, act, model.config.nll_beta)) / counts
        if not closed:
            return nll
        speed, gap = unroll(model, vectors[window_driver], batch)  # each driver's own policy, as in fine-tuning
        spacing_sq, speed_sq = replay_row_errors(speed, gap, batch)
        replay = [replay_loss(spacing_sq[w], speed_sq[w], batch.take(w), ft) if len(w) else torch.zeros(()) for w in windows_of]
        return ft.nll_weight * nll + torch.stack(replay)

    trainable = [p for p in net.parameters() if p.requires_grad]
    for p in trainable:
        p.requires_grad_(False)
    try:
        _optimise_rows(vectors, losses, steps=config.steps, lr=config.lr, clip=1.0, seed=config.seed)
    finally:
        for p in trainable:
            p.requires_grad_(True)
    return {d: vectors.detach().numpy()[i].copy() for i, d in enumerate(drivers)}


def _optimise_rows(vectors: nn.Parameter, losses, *, steps: int, lr: float, clip: float, seed: int) -> None:
    """:func:`~driverstyle.learn.finetune.optimise` for rows that do not interact: Adam (cosine-
    decayed ``lr``) on the sum of the rows' ``losses()``, each row's gradient norm clipped to
    ``clip`` on its own, each row ending at its own iterate of lowest loss (the start included)."""
    best_loss = torch.full((len(vectors),), math.inf)
    best = vectors.detach().clone()

    def remember(loss: torch.Tensor) -> None:
        better = loss.detach() < best_loss
        best_loss[better] = loss.detach()[better]
        best[better] = vectors.detach()[better]

    with one_thread(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        opt = torch.optim.Adam([vectors], lr=lr)
        for step in range(steps):
            opt.param_groups[0]["lr"] = lr * 0.5 * (1.0 + math.cos(math.pi * step / max(1, steps)))
            loss = losses()
            remember(loss)  # the rows' losses before this step's update
            opt.zero_grad()
            loss.sum().backward()
            with torch.no_grad():
                norm = vectors.grad.norm(dim=1, keepdim=True)
                vectors.grad.mul_(torch.clamp(clip / (norm + 1e-6), max=1.0))  # clip_grad_norm_'s rule, per row
            opt.step()
        with torch.no_grad():
            remember(losses())
            vectors.copy_(best)


def _grown(model: StyleBCModel, table: pd.DataFrame, new: list[str], vectors: list[np.ndarray]) -> StyleBCModel:
    """``model`` knowing ``new`` too, by ``vectors`` appended to C."""
    if not new:
        return model
    weights = driver_weights(table["driver_id"].astype(str).value_counts().reindex(new).to_numpy(), model.config)
    grown = copy.deepcopy(model.net)
    old = grown.style_table.weight.detach()
    grown.style_table = nn.Embedding(len(old) + len(new), old.shape[1])
    grown.style_table.weight.data.copy_(torch.cat([old, torch.as_tensor(np.stack(vectors))]))
    styles = driver_styles_of(table, new)
    return replace(
        model,
        net=grown,
        driver_ids=[*model.driver_ids, *new],
        driver_rows=np.r_[model.driver_rows, np.arange(len(old), len(old) + len(new))].astype(np.int64),
        driver_styles={**model.driver_styles, **styles},
        driver_weights=np.r_[model.driver_weights, weights],
    )
