"""Training: Style BC (the paper's Algorithm 1) for continuous car-following, and plain BC.

Every minibatch of rows makes one Algorithm-1 step (:meth:`StyleBCTrainer.step`):

1. Eq. 4: θ_target, ω_target by the target policy's Gaussian NLL on accel (its own Adam);
2. Eq. 2–3: the batch's rows of C (AdaGrad) and ω_style (Adam) by the style policy's NLL,
   θ_style getting no gradient;
3. Eq. 5: θ_style ← k·θ_style + (1−k)·θ_target.

With driver ids, C has one row per driver. With ``n_styles = N`` the driver ids are withheld and
each episode takes the row of Eq. 6 (highest likelihood), re-selected for all episodes at once
every ``reselect_epochs`` epochs. Hard re-selection is a local search that mostly keeps the
grouping it starts from, so the start matters: the first ``warmup_epochs`` give every episode its
own vector (the paper's N = number of episodes); the N of those that together explain all
episodes best (k-medoids on Eq. 6's errors) seed the grouping, which the style policy then learns
afresh; of ``restarts`` such runs the most likely is kept. Styles are told apart where drivers
meet the same situations: episodes of one style in situations no other episode shares (say,
only free road) may be grouped by situation instead.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
import torch
from torch import nn
from tqdm.auto import tqdm

from driverstyle.desired_speed import table_reference_speed
from driverstyle.learn.model import ALGOS, IDM_PRIOR_INIT, TABLE_ALGOS, StyleBCModel, StyleBCNet, TrainConfig, beta_nll, style_errors
from driverstyle.learn.networks import LaneRows, labels_under_rule, lane_loss
from driverstyle.learn.observation import (
    episode_codes, features_from_table, has_lane_changes, lane_features_from_table, lane_labels_from_table,
    DEFAULT_LANE_REST, open_lane_sides, shortest_interval, since_lane_change,
)
from driverstyle.table import table_sha256
from driverstyle.types import IDM_COLUMNS, DriverstyleError
from driverstyle.table import validate_table

__all__ = ["StyleBCTrainer", "TrainConfig", "TrainingData", "accel_rmse_per_driver", "assign_episodes", "train"]


@dataclass(frozen=True, kw_only=True, eq=False)
class TrainingData:
    """The rows of a table that can be learned from (finite accel), as arrays."""

    obs: np.ndarray  # float32 (n, n_features), raw features
    act: np.ndarray  # float32 (n,), accel m/s²
    driver_ids: list[str]  # sorted
    driver_codes: np.ndarray  # int64 (n,), index into driver_ids
    episode_codes: np.ndarray  # int64 (n,), index into episode_keys
    episode_keys: pd.DataFrame  # (driver_id, episode_id) per episode
    episode_driver: np.ndarray  # int64 (E,), driver code of each episode
    lane_obs: np.ndarray | None = None  # float32 (n, 10), the lane-change head's raw inputs; None: no head
    lane_labels: np.ndarray | None = None  # int64 (n,), class per row (index into LANE_CLASSES)
    lane_since: np.ndarray | None = None  # float64 (n,), s since the episode's last lane change (inf: none)

    @classmethod
    def from_table(cls, table: pd.DataFrame, *, history: int, lane_head: bool = False) -> "TrainingData":
        obs = features_from_table(table, history=history)
        # Read before anything else, so that a table without the neighbour columns fails first.
        lane_obs = lane_features_from_table(table) if lane_head else None
        lane_labels = lane_labels_from_table(table) if lane_head else None
        lane_since = since_lane_change(table) if lane_head else None
        act = table["accel"].to_numpy(dtype=np.float64)
        keep = np.isfinite(act)
        if not keep.any():
            raise DriverstyleError("the table has no rows with a finite accel to learn from")
        kept = table[keep]
        codes, keys = episode_codes(kept)
        driver_codes, driver_ids = pd.factorize(kept["driver_id"].astype(str), sort=True)
        return cls(
            obs=obs[keep],
            act=act[keep].astype(np.float32),
            driver_ids=[str(d) for d in driver_ids],
            driver_codes=driver_codes.astype(np.int64),
            episode_codes=codes,
            episode_keys=keys,
            episode_driver=np.searchsorted(np.asarray(driver_ids, dtype=object), keys["driver_id"].to_numpy(dtype=object)).astype(np.int64),
            lane_obs=None if lane_obs is None else lane_obs[keep],
            lane_labels=None if lane_labels is None else lane_labels[keep],
            lane_since=None if lane_since is None else lane_since[keep],
        )


class StyleBCTrainer:
    """Algorithm 1, steps 3–5, on minibatches of rows held as full tensors on the device."""

    def __init__(self, *, net: StyleBCNet, obs: torch.Tensor, act: torch.Tensor, codes: torch.Tensor, style_rows: torch.Tensor | None, config: TrainConfig, generator: torch.Generator,
                 lane: LaneRows | None = None):
        self.net = net
        self.lane = lane  # the lane-change head's rows (None: no head)
        self.obs = obs  # normalised, (n, n_features)
        self.act = act  # normalised, (n,)
        self.codes = codes  # episode of each row, (n,)
        self.style_rows = style_rows  # row of C per training row; None for bc
        self.config = config
        self.generator = generator  # shuffles the rows each epoch
        # fused: one kernel per optimiser step instead of a Python loop over parameters.
        self.target_opt = self._adam(net.target, list(net.target.parameters()))
        if net.style is not None:
            self.style_opt = self._adam(net.style, net.style.omega())
            self.set_style_table(net.style_table.weight.detach())

    @classmethod
    def from_data(cls, data: TrainingData, *, config: TrainConfig, with_style: bool, n_rows: int, episode_rows: torch.Tensor, seed: int) -> "StyleBCTrainer":
        """A fresh net (from torch's global generator) normalised on ``data``, and its trainer.

        C gets ``n_rows`` vectors; ``episode_rows[e]`` is the row of episode e.
        """
        device = torch.device(config.device)
        net = StyleBCNet(n_features=data.obs.shape[1], n_styles=n_rows, config=config, with_style=with_style, lane_head=data.lane_obs is not None)
        net.set_normalisation(data.obs, data.act)
        lane = None
        if data.lane_obs is not None:
            sides = open_lane_sides(data.lane_obs, data.obs[:, 0], data.lane_since, safety=config.lane_safety, rest=config.lane_rest)
            lane_labels = labels_under_rule(data.lane_labels, sides)
            net.set_lane_normalisation(data.lane_obs, data.obs, lane_labels, config.lane_class_power)
        net.to(device)
        if data.lane_obs is not None:
            lane = LaneRows.of(net, data.lane_obs, data.obs, data.lane_labels, sides, device)
        codes = torch.as_tensor(data.episode_codes, device=device)
        return cls(
            net=net,
            obs=net.normalise_obs(torch.as_tensor(data.obs, device=device)),
            act=(torch.as_tensor(data.act, device=device) - net.act_mean) / net.act_std,
            codes=codes,
            style_rows=episode_rows.to(device)[codes] if with_style else None,
            config=config,
            generator=torch.Generator().manual_seed(seed),
            lane=lane,
        )

    def _adam(self, policy, params: list[nn.Parameter]) -> torch.optim.AdamW:
        """Adam over ``params``, the lane-change head's among them (``policy.lane``) with the
        config's decoupled weight decay (none on the others: AdamW is then Adam exactly)."""
        lane = {id(p) for p in ([] if policy.lane is None else policy.lane.parameters())}
        groups = [{"params": [p for p in params if id(p) not in lane]},
                  {"params": [p for p in params if id(p) in lane], "weight_decay": self.config.lane_weight_decay}]
        return torch.optim.AdamW([g for g in groups if g["params"]], lr=self.config.lr, weight_decay=0.0, fused=True)

    def set_style_table(self, vectors: torch.Tensor) -> None:
        """Set C and restart its optimiser (after warm-up: the N chosen vectors)."""
        self.net.style_table = nn.Embedding.from_pretrained(vectors.clone(), freeze=False)
        # AdaGrad has no momentum: a row of C that no row of the batch uses gets a zero gradient
        # and stays exactly where it is (Eq. 2 updates only the batch's c), at dense-update cost.
        self.table_opt = torch.optim.Adagrad(self.net.style_table.parameters(), lr=self.config.style_lr, fused=True)

    def set_learning_rate(self, lr: float) -> None:
        """Learning rate of the networks' Adam optimisers (the style vectors keep AdaGrad's own decay)."""
        for opt in (self.target_opt, getattr(self, "style_opt", None)):
            for group in [] if opt is None else opt.param_groups:
                group["lr"] = lr

    def restart_style(self, n_rows: int) -> None:
        """Fresh ω_style and a fresh random C of ``n_rows`` vectors, with fresh optimisers (θ_style is kept)."""
        for head in (self.net.style.policy, self.net.style.lane or ()):
            for layer in head:
                if isinstance(layer, nn.Linear):
                    layer.reset_parameters()
        self.style_opt = self._adam(self.net.style, self.net.style.omega())
        self.set_style_table(torch.randn(n_rows, self.config.style_dim, device=self.obs.device) * self.config.style_init_std)

    def step(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One Algorithm-1 step on rows ``idx``; returns the (target, style) losses, detached."""
        obs, act = self.obs[idx], self.act[idx]
        lane = None if self.lane is None else self.lane.take(idx)
        # Eq. 4: the target policy sees the state only.
        if lane is None:
            mean, log_std = self.net.target(obs)
        else:  # the joint likelihood: the lane-change head shares θ_target's features
            features = self.net.target.shared(obs)
            mean, log_std = self.net.target.head(features, obs)
            target_lane = lane_loss(self.net.target.lane_logits(features, lane.x, obs=obs), lane.labels, lane.mask, lane.log_weights)
        if self.net.style is None:
            loss = beta_nll(mean, log_std, act, self.config.nll_beta)
            loss = (loss if lane is None else loss + target_lane).mean()
            self.target_opt.zero_grad(set_to_none=False)
            loss.backward()
            self.target_opt.step()
            return loss.detach(), None
        # Eq. 2–3: the style policy's gradient reaches c and ω_style only (θ_style has
        # requires_grad off). One NLL evaluation serves both policies, stacked.
        c = self.net.style_table(self.style_rows[idx])
        if lane is None:
            style_mean, style_log_std = self.net.style(obs, c)
        else:
            style_features = self.net.style.shared(obs)
            style_mean, style_log_std = self.net.style.styled(style_features, c, obs)
            style_lane = lane_loss(self.net.style.lane_logits(style_features, lane.x, c, obs=obs), lane.labels, lane.mask, lane.log_weights)
        losses = beta_nll(torch.stack([mean, style_mean]), torch.stack([log_std, style_log_std]), act, self.config.nll_beta)
        if lane is not None:
            losses = losses + torch.stack([target_lane, style_lane])
        losses = losses.mean(dim=1)
        optimisers = (self.target_opt, self.style_opt, self.table_opt)
        for opt in optimisers:
            opt.zero_grad(set_to_none=False)
        # The losses share no parameter, so one backward pass gives each network its own gradient.
        losses.sum().backward()
        for opt in optimisers:
            opt.step()
        self.soft_update()
        target_loss, style_loss = losses.detach()
        return target_loss, style_loss

    @torch.no_grad()
    def soft_update(self) -> None:
        """Eq. 5: θ_style ← k·θ_style + (1−k)·θ_target."""
        style, target = list(self.net.style.shared.parameters()), list(self.net.target.shared.parameters())
        torch._foreach_mul_(style, self.config.k)
        torch._foreach_add_(style, torch._foreach_mul(target, 1.0 - self.config.k))

    def epoch(self) -> tuple[float, float | None]:
        """One pass over all rows in a fresh random order; mean (target, style) loss per batch."""
        order = torch.randperm(len(self.obs), generator=self.generator).to(self.obs.device)
        losses = [self.step(idx) for idx in order.split(self.config.batch_size)]
        target = torch.stack([t for t, _ in losses]).mean().item()
        return target, (None if self.net.style is None else torch.stack([s for _, s in losses]).mean().item())


def assign_episodes(errors: torch.Tensor) -> torch.Tensor:
    """Eq. 6: each episode takes the row of C with the lowest error (``errors`` is E×N).

    A row left without episodes takes the worst-explained episode of a row that has several, so
    no vector drops out of training.
    """
    rows = errors.argmin(dim=1)
    n_styles = errors.shape[1]
    for row in range(n_styles):
        counts = torch.bincount(rows, minlength=n_styles)
        if counts[row] > 0:
            continue
        own = errors.gather(1, rows[:, None]).squeeze(1)
        own = torch.where(counts[rows] > 1, own, torch.tensor(-torch.inf))
        worst = int(own.argmax())
        if own[worst] == -torch.inf:
            break
        rows[worst] = row
    return rows


def group_episodes(net: StyleBCNet, obs: torch.Tensor, act: torch.Tensor, codes: torch.Tensor, n_styles: int, rng: np.random.Generator, *, max_probes: int = 128,
                   lane: LaneRows | None = None) -> torch.Tensor:
    """Starting style row (0..N-1) of every episode, from the per-episode vectors of the warm-up.

    Every episode is scored under (up to ``max_probes``) episode vectors by Eq. 6's criterion,
    as its regret over its best probe relative to its median regret, so that every episode
    counts alike whatever its noise. The N probes that leave the least total regret when each
    episode takes its best of them (k-medoids) stand for the styles; each episode joins its best.
    """
    vectors = net.style_table.weight.detach()
    n_episodes = len(vectors)  # one warm-up vector per episode
    probes = torch.as_tensor(np.sort(rng.permutation(n_episodes)[: max(max_probes, n_styles)]), device=vectors.device)
    errors = style_errors(net.style, vectors[probes], obs, act, codes, n_episodes, lane=lane).cpu().numpy().astype(np.float64)
    regret = errors - errors.min(axis=1, keepdims=True)
    regret /= np.maximum(np.median(regret, axis=1, keepdims=True), 1e-12)
    medoids = k_medoids(regret, n_styles)
    return assign_episodes(torch.as_tensor(regret[:, medoids])).to(vectors.device)


def k_medoids(cost: np.ndarray, k: int, *, sweeps: int = 10) -> np.ndarray:
    """k columns of ``cost`` (E×P) minimising Σ_e min over the chosen columns: greedy, then swaps."""

    def totals_with(others: list[int]) -> np.ndarray:  # the objective for each column added to others
        floor = cost[:, others].min(axis=1) if others else np.full(len(cost), np.inf)
        totals = np.minimum(floor[:, None], cost).sum(axis=0)
        totals[others] = np.inf
        return totals

    chosen: list[int] = []
    for _ in range(k):
        chosen.append(int(totals_with(chosen).argmin()))
    current = cost[:, chosen].min(axis=1).sum()
    for _ in range(sweeps):
        improved = False
        for slot in range(k):
            totals = totals_with(chosen[:slot] + chosen[slot + 1 :])
            column = int(totals.argmin())
            if totals[column] < current:
                chosen[slot], current, improved = column, totals[column], True
        if not improved:
            break
    return np.asarray(chosen)


@contextmanager
def _seeded(seed: int):
    """Seed torch's global generator (restored afterwards) and ask for deterministic kernels."""
    previous = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    threads = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True)
        # Minibatches of a few hundred rows through 128-wide layers: one thread is as fast as
        # two on an idle machine and tens of times faster on a busy one (threads spin-wait).
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(threads)
            torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])


def train(table: pd.DataFrame, *, algo: str = "stylebc", n_styles: int | None = None, config: TrainConfig | None = None, progress: bool = True) -> StyleBCModel:
    """Learn a Style BC (or, with ``algo="bc"``, a plain BC) policy from a validated trajectory table.

    With ``n_styles`` the driver ids are withheld from learning: N style vectors are shared by
    the episodes, each taking the one of Eq. 6; of ``config.restarts`` runs, the one that explains
    the episodes best is kept. ``progress`` shows a bar with the epoch's loss.
    """
    table = validate_table(table, "the table given to train()")  # the CLI's checks, for Python callers too
    config = config if config is not None else TrainConfig()
    if algo not in ALGOS:
        raise DriverstyleError(f"unknown algorithm {algo!r}; choose one of: {', '.join(ALGOS)}")
    if algo not in TABLE_ALGOS:
        raise DriverstyleError(f"{algo} learns in the simulator: use driverstyle.learn.gail.train_adversarial(table, algo={algo!r}, env=driverstyle.envs.CarFollowingEnv())")
    if n_styles is not None and (algo != "stylebc" or isinstance(n_styles, bool) or not isinstance(n_styles, int) or n_styles < 1):
        raise DriverstyleError(f"n_styles={n_styles!r}: give a positive number of styles, and only with algo 'stylebc'")
    if n_styles is not None and config.warmup_epochs >= config.epochs:
        raise DriverstyleError(f"n_styles needs warmup_epochs ({config.warmup_epochs}) below epochs ({config.epochs})")
    # The lane-change head: on for a table with lane changes unless config says otherwise.
    lane_head = has_lane_changes(table) if config.lane_changes is None else config.lane_changes
    if algo == "stylebc" and config.prior == "idm" and config.style_dim > len(IDM_PRIOR_INIT) and not lane_head:
        raise DriverstyleError(f"style_dim={config.style_dim} with prior 'idm': the entries after the IDM's {len(IDM_PRIOR_INIT)} are read by the "
                               f"lane-change head alone, and this policy has none; use style_dim={len(IDM_PRIOR_INIT)}")
    data = TrainingData.from_table(table, history=config.history, lane_head=lane_head)
    if lane_head and config.lane_rest is None:  # the rest the demonstrations show, stored with the model
        # From the rows kept (those with an accel): a change row always has one in generated and
        # FCD tables (its next row shows the new lane); a change on a row without one is not counted.
        shortest = shortest_interval(data.lane_since, data.lane_labels != 0)
        config = replace(config, lane_rest=DEFAULT_LANE_REST if shortest is None else shortest)
    if n_styles is not None and n_styles > len(data.episode_keys):
        # Each style vector is chosen by at least one episode; more vectors than episodes stay untrained.
        raise DriverstyleError(f"n_styles={n_styles} is more than the table's {len(data.episode_keys)} episodes: give at most {len(data.episode_keys)}")
    # Eq. 6's re-selection is a local search: independent runs, keep the most likely grouping.
    runs = config.restarts if n_styles is not None and n_styles < len(data.episode_keys) else 1
    fits = [
        _fit(data, algo=algo, n_styles=n_styles, config=config, seed=config.seed + run, progress=progress, label=f"train {algo}" + (f" {run + 1}/{runs}" if runs > 1 else ""))
        for run in range(runs)
    ]
    net, episode_rows, objective = min(fits, key=lambda fit: fit[2])
    unsupervised = n_styles is not None
    return StyleBCModel(
        algo=algo,
        config=config,
        net=net,
        driver_ids=data.driver_ids,
        driver_rows=_driver_rows(data, episode_rows, n_styles) if unsupervised else np.arange(len(data.driver_ids), dtype=np.int64),
        driver_styles=driver_styles_of(table, data.driver_ids),
        dt=_time_step(table),
        idm_params=_idm_params(table),
        episode_rows={(d, e): int(r) for d, e, r in zip(data.episode_keys["driver_id"], data.episode_keys["episode_id"], episode_rows)} if unsupervised else {},
        # Shrinkage only where each driver has its own vector.
        driver_weights=None if unsupervised else driver_weights(np.bincount(data.driver_codes, minlength=len(data.driver_ids)), config),
        table_sha256=table_sha256(table),  # lets report (and others) tell the training table from another
        reference_speed=table_reference_speed(table),  # simulate's V_ref for the speed-limit transfer
    )


def _fit(data: TrainingData, *, algo: str, n_styles: int | None, config: TrainConfig, seed: int, progress: bool, label: str) -> tuple[StyleBCNet, np.ndarray, float]:
    """One training run: the net (on the CPU), each episode's row of C, and (n_styles) the mean
    over episodes of Eq. 6's lowest NLL, normalised units (0 otherwise)."""
    n_episodes = len(data.episode_keys)
    with _seeded(seed):
        # Rows of C: one per driver. With n_styles: one per episode during warm-up (the paper's
        # N = number of episodes), then N shared by Eq. 6; with no more episodes than styles,
        # one per episode for good.
        reselect = n_styles is not None and n_styles < n_episodes
        warmup = config.warmup_epochs if reselect else 0
        if n_styles is None:
            table_size, episode_rows = len(data.driver_ids), torch.as_tensor(data.episode_driver)
        else:
            table_size, episode_rows = (n_episodes if reselect else n_styles), torch.arange(n_episodes)

        trainer = StyleBCTrainer.from_data(data, config=config, with_style=algo == "stylebc", n_rows=table_size, episode_rows=episode_rows, seed=seed)
        net, obs, act, codes = trainer.net, trainer.obs, trainer.act, trainer.codes
        episode_rows = episode_rows.to(codes.device)

        errors = lambda: style_errors(net.style, net.style_table.weight, obs, act, codes, n_episodes, lane=trainer.lane)  # noqa: E731
        bar = tqdm(range(config.epochs), desc=label, unit="epoch", disable=not progress)
        for epoch in bar:
            if reselect and epoch == warmup:
                episode_rows = group_episodes(net, obs, act, codes, n_styles, np.random.default_rng(seed), lane=trainer.lane)
                # The style policy learns the N groups afresh rather than from the per-episode vectors.
                trainer.restart_style(n_styles)
            elif reselect and epoch > warmup and (epoch - warmup) % config.reselect_epochs == 0:
                episode_rows = assign_episodes(errors())  # Eq. 6, every episode at once
            if reselect and epoch >= warmup:
                trainer.style_rows = episode_rows[codes]
            # Cosine decay: the noise of the last steps would otherwise decide the final model.
            trainer.set_learning_rate(config.lr * 0.5 * (1.0 + math.cos(math.pi * epoch / config.epochs)))
            target_loss, style_loss = trainer.epoch()
            bar.set_postfix({"loss": f"{target_loss:.3f}"} if style_loss is None else {"target_loss": f"{target_loss:.3f}", "style_loss": f"{style_loss:.3f}"})
        objective = 0.0
        if reselect:
            final = errors()
            episode_rows = assign_episodes(final)
            objective = float(final.gather(1, episode_rows[:, None]).mean())
    return net.to("cpu").eval(), episode_rows.cpu().numpy(), objective


def driver_weights(rows_per_driver: np.ndarray, config: TrainConfig) -> np.ndarray:
    """Each driver's blend weight (:attr:`StyleBCModel.driver_weights`) from its number of rows."""
    n = np.asarray(rows_per_driver, dtype=np.float64)
    return n / (n + config.shrink_rows) if config.shrink_rows else np.ones(len(n))


def _driver_rows(data: TrainingData, episode_rows: np.ndarray, n_styles: int) -> np.ndarray:
    """Row of C per driver when driver ids were withheld: the row most of its episodes chose."""
    votes = np.zeros((len(data.driver_ids), n_styles), dtype=np.int64)
    np.add.at(votes, (data.episode_driver, episode_rows), 1)
    return votes.argmax(axis=1).astype(np.int64)


def driver_styles_of(table: pd.DataFrame, driver_ids: list[str]) -> dict[str, str | None]:
    """Majority ``style`` per driver (ties: alphabetical), None where unknown."""
    styles = dict.fromkeys(driver_ids)
    if "style" in table.columns:
        labelled = table.loc[table["style"].notna(), ["driver_id", "style"]].astype(str)
        counts = labelled.groupby(["driver_id", "style"]).size().reset_index(name="n")
        counts = counts.sort_values(["driver_id", "n", "style"], ascending=[True, False, True]).drop_duplicates("driver_id")
        styles.update({d: s for d, s in zip(counts["driver_id"], counts["style"]) if d in styles})
    return styles


def _time_step(table: pd.DataFrame) -> float:
    """The table's time step, s: the median step within episodes."""
    codes, _ = episode_codes(table)
    t = table["t"].to_numpy(dtype=np.float64)
    order = np.lexsort((t, codes))
    same = codes[order][1:] == codes[order][:-1]
    steps = np.diff(t[order])[same]
    if not len(steps):
        raise DriverstyleError("cannot tell the time step: no episode of the table has two rows")
    return float(np.round(np.median(steps), 9))


def _idm_params(table: pd.DataFrame) -> dict[str, dict[str, float]]:
    """Each driver's ``idm_*`` columns (its first values), when the table has them all."""
    if not all(c in table.columns for c in IDM_COLUMNS):
        return {}
    first = table.assign(driver_id=table["driver_id"].astype(str)).groupby("driver_id")[list(IDM_COLUMNS)].first().dropna()
    return {str(d): {c: float(v) for c, v in row.items()} for d, row in first.iterrows()}


def accel_rmse_per_driver(model: StyleBCModel, table: pd.DataFrame) -> dict[str, float]:
    """Open-loop accel RMSE (m/s²) of ``model`` on each driver's rows of ``table``, sorted by id.

    Each row is acted on as its own driver (bc: the one policy); a driver a style model does not
    know by its population policy.
    """
    codes, drivers = pd.factorize(table["driver_id"].astype(str), sort=True)
    index = None if not model.uses_styles else model.lookup(drivers)[codes]
    predicted = model.act(features_from_table(table, history=model.config.history), index)
    error = (predicted - table["accel"].to_numpy(dtype=np.float64)) ** 2
    finite = np.isfinite(error)
    sums = np.bincount(codes[finite], weights=error[finite], minlength=len(drivers))
    counts = np.bincount(codes[finite], minlength=len(drivers))
    return {str(d): float(np.sqrt(s / c)) if c else float("nan") for d, s, c in zip(drivers, sums, counts)}
