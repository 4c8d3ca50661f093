"""Closed-loop fine-tuning of Style BC by a differentiable leader replay, and replay scoring.

Style BC learns from one-step accelerations, so a small bias of the mean action compounds when
the policy drives: under leader replay its gap drifts from the record. Here the style policy is
unrolled in torch over stretches of the training table behind one leader, with the kinematics
SUMO applies to a speed-controlled follower in ``driverstyle.replay.leader_replay``
(speed mode 0, ``setSpeed`` each step, SUMO's default Euler update):

    v[k+1] = max(0, v[k] + a[k]·dt),   x[k+1] = x[k] + v[k+1]·dt,
    gap[k+1] = gap[k] + (v_leader[k+1] − v[k+1])·dt,

the leader replaying its recorded speeds, the follower starting from the recorded speed and gap
with its observation history filled by that first state (as :class:`~driverstyle.drive.PolicyController`
does). The spacing error of the unrolled gaps against the recorded ones (by default the mean
over windows of each window's RMSE, so that every window counts alike) is differentiated through
the whole rollout (backpropagation through time) into the style policy's layers ω_style (and, if
asked, θ_style and the style vectors C), while a one-step β-NLL term on the recorded
accelerations keeps the policy a likelihood model of the drivers (what Eq. 6 and ``identify``
rely on). The defaults were chosen on a held-out time split of the training part of NGSIM I-80
(first 70 % of each episode's first 70 % to tune, the rest to validate, 3–5 seeds): the
closed-loop error then generalises; more steps, a tuned C or a tuned θ_style fit the training
stretches better and the held-out ones worse.

:func:`replay_errors` runs the same rollout without gradients for every episode of a table under
every known style vector at once: the closed-loop counterpart of Eq. 6's criterion.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np
import pandas as pd
import torch

from driverstyle.learn.model import IDM_PRIOR_INIT, StyleBCModel, beta_nll, safe_accel
from driverstyle.learn.observation import features_from_table
from driverstyle.segments import COLLISION_SPACING_ERROR, Segment, replay_segments
from driverstyle.types import GAP_RANGE, DriverstyleError, UnknownDriverError
from driverstyle.table import validate_table

__all__ = ["FinetuneConfig", "ReplayBatch", "chunked_replay_loss", "finetune_replay", "replay_errors", "replay_row_errors", "unroll"]


@dataclass(frozen=True, kw_only=True)
class FinetuneConfig:
    """Hyper-parameters of the closed-loop fine-tuning."""

    steps: int = 40  # optimiser steps, each over every window of the table (or windows_per_step of them; chosen on a validation split: more overfit)
    window: float = 20.0  # s, length of an unrolled window (truncated backpropagation through time)
    stride: float = 5.0  # s between the starts of two windows of one stretch
    min_window: float = 5.0  # s; shorter remainders of a stretch are not windows
    lr: float = 1e-3  # Adam learning rate of ω_style (and θ_style with train_shared)
    # Adam learning rate of ω_target, the population policy: one policy for every driver climbs
    # at 1e-3 on some seeds of the validation split (3e-4: stable across 3 seeds, as good at best).
    target_lr: float = 3e-4
    style_lr: float = 1e-2  # Adam learning rate of the style vectors C
    # Also fine-tune the shared layers θ: θ_style in the style stage, θ_target in the population
    # stage (otherwise only the policy layers ω, and C, move).
    train_shared: bool = False
    # Also fine-tune the style vectors C; None: exactly when the policy has the "idm" prior. For
    # the paper's policy off: the closed-loop error then corrects the policy layers shared by all
    # drivers and C stays as Style BC learned it (Eq. 6, identify), and on a held-out time split
    # of NGSIM I-80 (3 seeds) freezing C generalised as well or better. With the prior, c holds
    # the driver's IDM parameters, and fitting them in closed loop is per-driver calibration.
    tune_styles: bool | None = None
    # Also fine-tune ω_target, the population policy that drives drivers the model does not know,
    # by the same closed-loop objective on every stretch (BC models always are).
    tune_target: bool = True
    # With the idm prior: tune the population policy first and start the style policy from it
    # (None: yes; False: the style policy goes on from its one-step training).
    style_from_target: bool | None = None
    # Windows unrolled per optimiser step: all of them when the table has no more (NGSIM I-80's
    # 1,002 windows, so its figures are those of full-batch steps), else a fresh seeded sample of
    # this many each step, so that a step's time and memory do not grow with the table.
    windows_per_step: int = 1024
    # Windows unrolled at once inside a step; their gradients add up to the step's (the same
    # objective): it bounds the memory of backpropagation through time, ~1 MB per window of 20 s.
    # 256 made NGSIM I-80's default train about 1.9× slower than one chunk of its 1,002 windows (a
    # step of small chunks pays torch's per-operation cost more often); 512 as fast as 1,024.
    chunk_windows: int = 512
    window_rmse: bool = True  # mean of the windows' RMSE (each window counts alike; better on a held-out split than pooled squared errors)
    speed_weight: float = 0.0  # weight of the speed error, m²/(m/s)², next to the spacing error
    nll_weight: float = 0.1  # weight of the one-step β-NLL on the recorded accel (normalised units)
    nll_batch: int = 2048  # recorded rows per step for the β-NLL term
    style_l2: float = 0.0  # weight of the mean squared norm of the used style vectors
    clip: float = 1.0  # gradient-norm clip
    seed: int = 0

    def __post_init__(self) -> None:
        bad = []
        if not (isinstance(self.steps, int) and self.steps >= 0):
            bad.append(f"steps={self.steps!r}")
        if not (self.window > 0 and self.stride > 0 and 0 < self.min_window <= self.window):
            bad.append(f"window={self.window!r} stride={self.stride!r} min_window={self.min_window!r}")
        if not (self.lr > 0 and self.style_lr > 0 and self.target_lr > 0 and self.clip > 0):
            bad.append(f"lr={self.lr!r} style_lr={self.style_lr!r} target_lr={self.target_lr!r} clip={self.clip!r}")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (self.windows_per_step, self.chunk_windows)):
            bad.append(f"windows_per_step={self.windows_per_step!r} chunk_windows={self.chunk_windows!r} (positive integers)")
        if min(self.speed_weight, self.nll_weight, self.style_l2) < 0 or not (isinstance(self.nll_batch, int) and self.nll_batch > 0):
            bad.append(f"speed_weight={self.speed_weight!r} nll_weight={self.nll_weight!r} nll_batch={self.nll_batch!r} style_l2={self.style_l2!r}")
        if bad:
            raise DriverstyleError(f"invalid fine-tuning configuration: {'; '.join(bad)}")


@dataclass(frozen=True, eq=False)
class ReplayBatch:
    """Stretches behind one leader, padded to one length T (the last value repeats past the end)."""

    speed: torch.Tensor  # (B, T) m/s, recorded follower speed
    gap: torch.Tensor  # (B, T) m, recorded gap
    leader_speed: torch.Tensor  # (B, T) m/s, recorded leader speed
    mask: torch.Tensor  # (B, T) bool: the rows a replay scores (all of a stretch's but its first, the given state)
    item: np.ndarray  # (B,) int, which input (segment) each row comes from

    @classmethod
    def from_arrays(cls, arrays: list[tuple[np.ndarray, np.ndarray, np.ndarray]], item: np.ndarray | None = None) -> "ReplayBatch":
        """``arrays``: (speed, gap, leader_speed) of every stretch, each at least 2 rows."""
        if not arrays:
            raise DriverstyleError("no stretch behind one leader to replay")
        length = max(len(s) for s, _, _ in arrays)
        pad = lambda x: np.pad(np.asarray(x, dtype=np.float64), (0, length - len(x)), mode="edge")  # noqa: E731
        mask = np.zeros((len(arrays), length), dtype=bool)
        for i, (s, _, _) in enumerate(arrays):
            mask[i, 1 : len(s)] = True
        as_t = lambda k: torch.as_tensor(np.stack([pad(a[k]) for a in arrays]), dtype=torch.float32)  # noqa: E731
        return cls(as_t(0), as_t(1), as_t(2), torch.as_tensor(mask), np.arange(len(arrays)) if item is None else np.asarray(item))

    def take(self, rows: torch.Tensor) -> "ReplayBatch":
        return ReplayBatch(self.speed[rows], self.gap[rows], self.leader_speed[rows], self.mask[rows], self.item[rows.numpy()])


def _features(speed: torch.Tensor, gap: torch.Tensor, leader_speed: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`~driverstyle.learn.observation.features_from_arrays` for one row per
    vehicle (a replayed leader always exists; beyond GAP_RANGE it reads as none)."""
    has_leader = gap <= GAP_RANGE
    return torch.stack([
        speed,
        torch.where(has_leader, gap, torch.full_like(gap, GAP_RANGE)),
        torch.where(has_leader, leader_speed - speed, torch.zeros_like(gap)),
        has_leader.to(speed.dtype),
    ], dim=-1)


def replay_row_errors(speed: torch.Tensor, gap: torch.Tensor, batch: "ReplayBatch") -> tuple[torch.Tensor, torch.Tensor]:
    """Squared spacing (m²) and speed ((m/s)²) errors of every row of an unrolled ``batch``, by
    the rule of :mod:`driverstyle.segments`: from the first negative gap on, a row counts
    COLLISION_SPACING_ERROR and the recorded speed (no gradient flows through those rows).
    Rows outside ``batch.mask`` are zero."""
    collided = torch.cummax((gap < 0).to(torch.int8), dim=1).values.bool()
    spacing = torch.where(collided, torch.full_like(gap, COLLISION_SPACING_ERROR**2), (gap - batch.gap) ** 2)
    speed_sq = torch.where(collided, batch.speed**2, (speed - batch.speed) ** 2)
    return spacing * batch.mask, speed_sq * batch.mask


def unroll(model: StyleBCModel, vectors: torch.Tensor | None, batch: ReplayBatch, *, weights: torch.Tensor | None = None, dt: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Leader replay of ``batch`` in torch, each row driven by the style policy with its row of
    ``vectors`` (B×d style vectors) moved towards the target policy by ``weights`` (B,; None: all
    1, see :attr:`StyleBCModel.driver_weights`), or with ``vectors`` None by the target
    (population) policy alone; the action capped as :meth:`StyleBCModel.cap` caps it. Returns
    the simulated (speed m/s, gap m), both (B, T), the first column the recorded initial state.
    Differentiable in the policies and the vectors."""
    net, config = model.net, model.config
    if vectors is not None and net.style is None:
        raise DriverstyleError(f"a replay with style vectors needs a Style BC model (this one is {model.algo})")
    dt = model.dt if dt is None else dt
    history = int(config.history)
    # Blend only where some row moves towards the target policy (decided once, not per step).
    blend = vectors is not None and weights is not None and not bool((weights == 1).all())
    speed, gap = batch.speed[:, 0], batch.gap[:, 0]
    past = [_features(speed, gap, batch.leader_speed[:, 0])] * (history + 1)
    speeds, gaps = [speed], [gap]
    for k in range(batch.speed.shape[1] - 1):
        x = net.normalise_obs(torch.cat(past, dim=-1))
        if vectors is None:
            mean, _ = net.target(x)
        else:
            mean, _ = net.style(x, vectors)
            if blend:
                target, _ = net.target(x)
                mean = target + weights * (mean - target)
        accel = mean * net.act_std + net.act_mean
        if config.safety:
            bound = safe_accel(speed, gap, batch.leader_speed[:, k], dt=dt, decel=config.safe_decel, reaction=config.safe_reaction)
            accel = torch.clamp(torch.minimum(accel, bound), min=-config.max_decel)
        speed = torch.relu(speed + accel * dt)
        gap = gap + (batch.leader_speed[:, k + 1] - speed) * dt
        speeds.append(speed)
        gaps.append(gap)
        past = [_features(speed, gap, batch.leader_speed[:, k + 1]), *past[:history]]
    return torch.stack(speeds, dim=1), torch.stack(gaps, dim=1)


def replay_windows(segments: list[Segment], *, window: float, stride: float, min_window: float) -> tuple[list, np.ndarray]:
    """Windows of ``window`` s starting every ``stride`` s in every segment (the remainder of a
    segment when it is at least ``min_window`` s long); and the segment of each window."""
    arrays, which = [], []
    for i, seg in enumerate(segments):
        n, w, s, m = len(seg.speed), int(round(window / seg.dt)), max(1, int(round(stride / seg.dt))), int(round(min_window / seg.dt))
        for start in range(0, max(1, n - m), s):
            stop = min(n, start + w + 1)
            if stop - start - 1 < m and start > 0:
                break
            arrays.append((seg.speed[start:stop], seg.gap[start:stop], seg.leader_speed[start:stop]))
            which.append(i)
            if stop == n:
                break
    return arrays, np.asarray(which, dtype=np.int64)


def _driver_rows(model: StyleBCModel, driver_ids) -> torch.Tensor:
    return torch.as_tensor(model.driver_rows[[model.driver_index(d) for d in driver_ids]], dtype=torch.int64)


def replay_loss(spacing_sq: torch.Tensor, speed_sq: torch.Tensor, batch: ReplayBatch, config: FinetuneConfig) -> torch.Tensor:
    """The closed-loop objective: each window's spacing RMSE (m), averaged (or the pooled RMSE)."""
    err = _window_error(spacing_sq, speed_sq, config)
    if config.window_rmse:
        return _window_rmse(err, batch).mean()
    return torch.sqrt(err.sum() / batch.mask.sum() + 1e-6)


def _window_error(spacing_sq: torch.Tensor, speed_sq: torch.Tensor, config: FinetuneConfig) -> torch.Tensor:
    return spacing_sq + config.speed_weight * speed_sq


def _window_rmse(err: torch.Tensor, batch: ReplayBatch) -> torch.Tensor:
    return torch.sqrt(err.sum(dim=1) / batch.mask.sum(dim=1) + 1e-6)


def chunked_replay_loss(run: Callable[[ReplayBatch, torch.Tensor], tuple[torch.Tensor, torch.Tensor]], arrays: list, chosen: torch.Tensor, config: FinetuneConfig) -> torch.Tensor:
    """:func:`replay_loss` of the windows ``arrays[chosen]`` (``chosen`` a 1-D int64 tensor),
    unrolled ``config.chunk_windows`` at a time by ``run(batch, chosen_part) -> (speed, gap)``.
    With gradients enabled each chunk's share of the loss is backpropagated as soon as it is
    unrolled, so the gradients accumulated are the loss's while at most one chunk's graph is
    held: memory bounded by the chunk, not by the table. Returns the loss's value, detached.
    (The pooled RMSE takes a pass without gradients first: its scale needs every chunk's sum.)"""
    chunks = chosen.split(config.chunk_windows)
    grad = torch.is_grad_enabled()

    def errors():
        for part in chunks:
            batch = ReplayBatch.from_arrays([arrays[i] for i in part.tolist()], item=part.numpy())
            yield batch, _window_error(*replay_row_errors(*run(batch, part), batch), config)

    if config.window_rmse:
        total = torch.zeros(())
        for batch, err in errors():
            share = _window_rmse(err, batch).sum() / len(chosen)
            if grad:
                share.backward()
            total += share.detach()
        return total
    with torch.no_grad():
        sums = [(err.sum(), batch.mask.sum()) for batch, err in errors()]
        rows = sum(int(m) for _, m in sums)
        loss = torch.sqrt(sum(e for e, _ in sums) / rows + 1e-6)
    if grad:
        for _, err in errors():  # d sqrt(S/M + ε) = dS / (2 M sqrt(S/M + ε))
            (err.sum() / (2 * rows * loss)).backward()
    return loss


@dataclass(frozen=True, eq=False)
class _Anchor:
    """Recorded rows (normalised) for the one-step β-NLL term, with each row's row of C."""

    obs: torch.Tensor
    act: torch.Tensor
    rows: torch.Tensor | None

    @classmethod
    def from_table(cls, model: StyleBCModel, table: pd.DataFrame, rows_of) -> "_Anchor":
        accel = table["accel"].to_numpy(dtype=np.float64)
        keep = np.isfinite(accel)
        net = model.net
        obs = net.normalise_obs(torch.as_tensor(features_from_table(table, history=model.config.history)[keep]))
        act = (torch.as_tensor(accel[keep], dtype=torch.float32) - net.act_mean) / net.act_std
        return cls(obs, act, None if rows_of is None else rows_of(table["driver_id"].astype(str).to_numpy()[keep]))


def optimise(groups: list[dict], loss_fn: Callable[[], torch.Tensor], *, steps: int, clip: float, seed: int, progress: str | None = None, on_step: Callable[[int], None] | None = None) -> None:
    """Adam over parameter ``groups`` (each with its base ``lr``, cosine-decayed over ``steps``) on
    ``loss_fn()``, on one thread, seeded; the gradient norm clipped to ``clip``. The parameters end
    at the iterate of lowest loss (the start included): a closed-loop objective through hundreds of
    steps can climb, and an optimisation then never leaves the model worse on its own data.
    A ``loss_fn`` may accumulate its gradient itself (as :func:`chunked_replay_loss` does, the
    gradients zeroed before each call) and return the loss detached: it is then not backpropagated."""
    params = [p for g in groups for p in g["params"]]
    best_loss, best = math.inf, None

    def remember(loss: float) -> None:
        nonlocal best_loss, best
        if loss < best_loss:
            best_loss, best = loss, [p.detach().clone() for p in params]

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            opt = torch.optim.Adam([dict(g) for g in groups])
            for step in range(steps):
                scale = 0.5 * (1.0 + math.cos(math.pi * step / max(1, steps)))
                for group, base in zip(opt.param_groups, groups):
                    group["lr"] = base["lr"] * scale
                opt.zero_grad()
                loss = loss_fn()
                remember(loss.item())  # the loss of the parameters before this step's update
                if loss.requires_grad:
                    loss.backward()
                torch.nn.utils.clip_grad_norm_(params, clip)
                opt.step()
                if on_step is not None:
                    on_step(step)
                if progress and (step % 10 == 0 or step == steps - 1):
                    print(f"{progress} step {step}: loss {loss.item():.4f}", flush=True)
            with torch.no_grad():
                remember(loss_fn().item())
                for p, value in zip(params, best):
                    p.copy_(value)
    finally:
        torch.set_num_threads(threads)


def finetune_replay(model: StyleBCModel, table: pd.DataFrame, *, config: FinetuneConfig | None = None, progress: bool = False, on_step: Callable[[int, StyleBCModel], None] | None = None) -> StyleBCModel:
    """A copy of ``model`` whose policy layers are fine-tuned so that leader replay of ``table``
    (validated; the drivers must be known to the model) follows the recorded gaps: ω_style with
    every driver's own vector (Style BC), and ω_target, the population policy, alone
    (``config.tune_target``, and always for BC). θ, and C unless ``config.tune_styles``, stay as
    trained. Seeded by ``config.seed``.

    ``on_step(step, model)``, when given, is called after every optimiser step with the model
    being tuned (e.g. to follow a validation error); it must not change the model."""
    table = validate_table(table, "the table given to finetune_replay()")  # the CLI's checks, for Python callers too
    config = config if config is not None else FinetuneConfig()
    if model.algo not in ("stylebc", "bc"):
        raise DriverstyleError(f"replay fine-tuning needs a Style BC or BC model (this one is {model.algo})")
    unknown = sorted(set(table["driver_id"].astype(str)) - set(model.driver_ids))
    if unknown and model.algo == "stylebc":
        raise UnknownDriverError(f"the model does not know driver(s) {', '.join(unknown[:5])}: fine-tune on the drivers it was trained on")
    segments = [s for s in replay_segments(table) if abs(s.dt - model.dt) < 1e-9]
    if not segments:
        raise DriverstyleError(f"no stretch of the table follows one leader for 5 s or more at dt = {model.dt} s: nothing to fine-tune on")
    # The windows are views of the segments' arrays; each step unrolls its share of them chunk by
    # chunk (chunked_replay_loss), so no tensor of every window is ever built.
    arrays, which = replay_windows(segments, window=config.window, stride=config.stride, min_window=config.min_window)
    if not arrays:
        raise DriverstyleError("no stretch behind one leader to replay")

    net = copy.deepcopy(model.net)
    tuned = replace(model, net=net, finetune_config=asdict(config))
    styled = net.style is not None
    tune_target = config.tune_target or not styled
    if styled:
        window_rows = _driver_rows(model, [segments[i].driver_id for i in which])
    anchor = _Anchor.from_table(model, table, (lambda ids: _driver_rows(model, ids)) if styled else None)
    beta = model.config.nll_beta

    def nll_batch(generator: torch.Generator) -> torch.Tensor:
        return torch.randint(len(anchor.obs), (min(config.nll_batch, len(anchor.obs)),), generator=generator)

    def step_windows(generator: torch.Generator) -> torch.Tensor:
        """This step's windows: all of them, or a fresh sample of ``windows_per_step`` (in order)."""
        if len(arrays) <= config.windows_per_step:
            return torch.arange(len(arrays))
        return torch.randperm(len(arrays), generator=generator)[: config.windows_per_step].sort().values

    def add(loss: torch.Tensor, term: torch.Tensor) -> torch.Tensor:
        """``loss`` (detached, its gradient accumulated) plus ``term``, whose gradient is added too."""
        if torch.is_grad_enabled():
            term.backward()
        return loss + term.detach()

    def style_loss(generator: torch.Generator) -> torch.Tensor:
        # Each driver's own style policy (weight 1): the shrinkage towards the population is
        # applied when the model drives, as it was validated.
        loss = chunked_replay_loss(lambda batch, part: unroll(tuned, net.style_table(window_rows[part]), batch), arrays, step_windows(generator), config)
        if config.nll_weight > 0:
            idx = nll_batch(generator)
            mean, log_std = net.style(anchor.obs[idx], net.style_table(anchor.rows[idx]))
            loss = add(loss, config.nll_weight * beta_nll(mean, log_std, anchor.act[idx], beta).mean())
        if config.style_l2 > 0:
            loss = add(loss, config.style_l2 * (net.style_table.weight[:, :tuned_entries]**2).sum(dim=1).mean())
        return loss

    def target_loss(generator: torch.Generator) -> torch.Tensor:
        loss = chunked_replay_loss(lambda batch, part: unroll(tuned, None, batch), arrays, step_windows(generator), config)
        if config.nll_weight > 0:
            idx = nll_batch(generator)
            mean, log_std = net.target(anchor.obs[idx])
            loss = add(loss, config.nll_weight * beta_nll(mean, log_std, anchor.act[idx], beta).mean())
        return loss

    # Two optimisations, each with its own optimiser and gradient clip: a shared clip lets one
    # policy's large closed-loop gradients starve the other's (measured on the validation split).
    stages = []
    # With the idm prior the two policies have the same layers (c sets the IDM, it is no input of
    # ω_style): the population policy is tuned first and the style policy starts from it, so that
    # each driver's policy is the population's moved by its own IDM parameters.
    from_target = styled and model.config.prior != "none" and config.style_from_target is not False
    # The closed loop drives the accel head alone: with the idm prior it tunes c's IDM entries and
    # leaves the lane-change head's own entries after them (LANE_STYLE_DIM) as training set them.
    tuned_entries = len(IDM_PRIOR_INIT) if model.config.prior != "none" else model.config.style_dim
    if styled:
        groups = [{"params": net.style.omega() + (list(net.style.shared.parameters()) if config.train_shared else []), "lr": config.lr}]
        if config.tune_styles or (config.tune_styles is None and model.config.prior != "none"):
            groups.append({"params": list(net.style_table.parameters()), "lr": config.style_lr})
        stages.append(("fine-tune style policy", groups, style_loss))
    if tune_target:
        stages.insert(0 if from_target else len(stages), ("fine-tune population policy", [{"params": net.target.omega() + (list(net.target.shared.parameters()) if config.train_shared else []), "lr": config.target_lr}], target_loss))

    def after(step: int) -> None:
        if on_step is not None:
            net.eval()
            on_step(step, tuned)
            net.train()

    try:
        for label, groups, loss_of in stages:
            if from_target and loss_of is style_loss:
                with torch.no_grad():
                    # Each policy keeps its own lane-change head: the MLPs differ in width (the
                    # style one also takes c), and the style's mobil prior is the base its drivers'
                    # lane entries move (the target's is the population's own fit).
                    state = {k: v for k, v in net.target.state_dict().items() if not k.startswith(("lane.", "lane_prior."))}
                    net.style.load_state_dict({**net.style.state_dict(), **state})
                    net.style_table.weight[:, :tuned_entries].zero_()  # every driver starts as the population
            for p in net.parameters():
                p.requires_grad_(False)
            for g in groups:
                for p in g["params"]:
                    p.requires_grad_(True)
            net.train()
            generator = torch.Generator().manual_seed(config.seed)
            optimise(groups, lambda: loss_of(generator), steps=config.steps, clip=config.clip, seed=config.seed,
                     progress=label if progress else None, on_step=after)
    finally:
        # As trained: θ_style moves only by Eq. 5, everything else learns by gradient.
        for p in net.parameters():
            p.requires_grad_(True)
        if styled:
            net.style.shared.requires_grad_(False)
    net.eval()
    return tuned


def replay_errors(model: StyleBCModel, table: pd.DataFrame, *, chunk: int = 8192) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Leader replay (in torch, SUMO's kinematics) of every episode of ``table`` under every
    known driver's style vector. Returns the spacing RMSE (m) and the speed RMSE (m/s) over all
    replayed rows of each episode, indexed by (driver_id, episode_id), one column per driver of
    ``model.driver_ids``; NaN for an episode without a stretch behind one leader of 5 s or more.
    A rollout that collides is scored by the rule of :mod:`driverstyle.segments`, as in SUMO."""
    if not model.uses_styles:
        raise DriverstyleError(f"replay scoring needs a model with style vectors (this one is {model.algo})")
    keys = table[["driver_id", "episode_id"]].astype(str).drop_duplicates()
    index = pd.MultiIndex.from_frame(keys)
    n_drivers = len(model.driver_ids)
    spacing = np.full((len(index), n_drivers), np.nan)
    speed_err = np.full((len(index), n_drivers), np.nan)
    segments = [s for s in replay_segments(table) if abs(s.dt - model.dt) < 1e-9]
    if not segments:
        return pd.DataFrame(spacing, index=index, columns=model.driver_ids), pd.DataFrame(speed_err, index=index, columns=model.driver_ids)
    position = {k: i for i, k in enumerate(index)}
    seg_episode = np.array([position[(s.driver_id, s.episode_id)] for s in segments])
    batch = ReplayBatch.from_arrays([(s.speed, s.gap, s.leader_speed) for s in segments])
    vectors = model.net.style_table.weight.detach()[torch.as_tensor(model.driver_rows)]
    weights = torch.as_tensor(model.driver_weights, dtype=torch.float32)
    n_seg = len(segments)
    sums = np.zeros((2, n_seg, n_drivers))
    counts = batch.mask.sum(dim=1).numpy()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            pairs = np.stack(np.meshgrid(np.arange(n_seg), np.arange(n_drivers), indexing="ij"), axis=-1).reshape(-1, 2)
            for lo in range(0, len(pairs), chunk):
                part = pairs[lo : lo + chunk]
                sub = batch.take(torch.as_tensor(part[:, 0]))
                # Each candidate driver as the model drives it (its shrinkage weight included), so
                # these errors are those SUMO's leader replay gives for that driver.
                v, g = unroll(model, vectors[torch.as_tensor(part[:, 1])], sub, weights=weights[torch.as_tensor(part[:, 1])])
                spacing_sq, speed_sq = replay_row_errors(v, g, sub)
                sums[0, part[:, 0], part[:, 1]] = spacing_sq.sum(dim=1).numpy()
                sums[1, part[:, 0], part[:, 1]] = speed_sq.sum(dim=1).numpy()
    finally:
        torch.set_num_threads(threads)
    total = np.zeros((2, len(index), n_drivers))
    np.add.at(total, (slice(None), seg_episode), sums)
    rows = np.bincount(seg_episode, weights=counts, minlength=len(index))
    with np.errstate(invalid="ignore", divide="ignore"):
        spacing, speed_err = np.sqrt(total / rows[None, :, None])
    spacing[rows == 0], speed_err[rows == 0] = np.nan, np.nan
    return pd.DataFrame(spacing, index=index, columns=model.driver_ids), pd.DataFrame(speed_err, index=index, columns=model.driver_ids)
