"""Training: Style BC (the paper's Algorithm 1) for continuous car-following, and plain BC.

Every minibatch of rows makes one Algorithm-1 step (:meth:`StyleBCTrainer.step`):

1. Eq. 4: θ_target, ω_target by the target policy's Gaussian NLL on accel (its own Adam);
2. Eq. 2–3: the batch's rows of C (SparseAdam) and ω_style (Adam) by the style policy's NLL,
   θ_style getting no gradient;
3. Eq. 5: θ_style ← k·θ_style + (1−k)·θ_target.

With driver ids, C has one row per driver. With ``n_styles = N`` each episode takes the row of
Eq. 6 (highest likelihood), re-selected for all episodes at the start of every epoch. So that the
N vectors do not collapse onto one, the first ``warmup_epochs`` give every episode its own vector
(the paper's N = number of episodes) and k-means groups those into the N starting vectors.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from torch import nn
from tqdm.auto import tqdm

from driverstyle.learn.model import ALGOS, StyleBCModel, StyleBCNet, TrainConfig, gaussian_nll, style_errors
from driverstyle.learn.observation import episode_codes, features_from_table, n_features
from driverstyle.types import IDM_COLUMNS, DriverstyleError

__all__ = ["TrainConfig", "TrainingData", "StyleBCTrainer", "train", "assign_episodes", "accel_rmse_per_driver"]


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

    @classmethod
    def from_table(cls, table: pd.DataFrame, *, history: int) -> "TrainingData":
        obs = features_from_table(table, history=history)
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
        )


class StyleBCTrainer:
    """Algorithm 1, steps 3–5, on minibatches of rows held as full tensors on the device."""

    def __init__(self, *, net: StyleBCNet, obs: torch.Tensor, act: torch.Tensor, style_rows: torch.Tensor | None, config: TrainConfig, generator: torch.Generator):
        self.net = net
        self.obs = obs  # normalised, (n, n_features)
        self.act = act  # normalised, (n,)
        self.style_rows = style_rows  # row of C per training row; None for bc
        self.config = config
        self.generator = generator  # shuffles the rows each epoch
        # fused: one kernel per optimiser step instead of a Python loop over parameters.
        self.target_opt = torch.optim.Adam(net.target.parameters(), lr=config.lr, fused=True)
        if net.style is not None:
            self.style_opt = torch.optim.Adam(net.style.policy.parameters(), lr=config.lr, fused=True)
            self.set_style_table(net.style_table.weight.detach())

    def set_style_table(self, vectors: torch.Tensor) -> None:
        """Set C (and restart its optimiser), e.g. warm-up vectors → N k-means centroids."""
        self.net.style_table = nn.Embedding.from_pretrained(vectors.clone(), freeze=False)
        # AdaGrad has no momentum: a row of C that no row of the batch uses gets a zero gradient
        # and stays exactly where it is (Eq. 2 updates only the batch's c), at dense-update cost.
        self.table_opt = torch.optim.Adagrad(self.net.style_table.parameters(), lr=self.config.style_lr, fused=True)

    def step(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One Algorithm-1 step on rows ``idx``; returns the (target, style) losses, detached."""
        obs, act = self.obs[idx], self.act[idx]
        # Eq. 4: the target policy sees the state only.
        mean, log_std = self.net.target(obs)
        if self.net.style is None:
            loss = gaussian_nll(mean, log_std, act).mean()
            self.target_opt.zero_grad(set_to_none=False)
            loss.backward()
            self.target_opt.step()
            return loss.detach(), None
        # Eq. 2–3: the style policy's gradient reaches c and ω_style only (θ_style has
        # requires_grad off). One NLL evaluation serves both policies, stacked.
        style_mean, style_log_std = self.net.style(obs, self.net.style_table(self.style_rows[idx]))
        losses = gaussian_nll(torch.stack([mean, style_mean]), torch.stack([log_std, style_log_std]), act).mean(dim=1)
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


def split_style(net: StyleBCNet, obs: torch.Tensor, act: torch.Tensor, codes: torch.Tensor, episode_rows: torch.Tensor, n_active: int, step: float) -> torch.Tensor:
    """Bring row ``n_active`` of C into use by splitting the row whose episodes disagree most.

    Each episode's mean NLL gradient with respect to its style vector says where it would move
    c. In the row where those gradients spread most, the principal direction u of the spread
    divides the episodes in two: one half keeps c + step·u, the other takes c − step·u in the
    new row (the splitting initialisation of vector quantisation). Returns the new episode rows.
    """
    table = net.style_table.weight
    c = table.detach()[episode_rows[codes]].requires_grad_()
    with torch.no_grad():
        features = net.style.shared(obs)
    mean, log_std = net.style.styled(features, c)
    (grad,) = torch.autograd.grad(gaussian_nll(mean, log_std, act).sum(), c)
    n_episodes = len(episode_rows)
    counts = torch.bincount(codes, minlength=n_episodes).clamp(min=1)[:, None]
    grads = torch.zeros(n_episodes, table.shape[1], device=grad.device).index_add_(0, codes, grad) / counts

    best = None
    for row in range(n_active):
        members = episode_rows == row
        if members.sum() < 2:
            continue
        centred = grads[members] - grads[members].mean(dim=0)
        _, spread, directions = torch.linalg.svd(centred, full_matrices=False)
        if best is None or spread[0] > best[0]:
            best = (spread[0], row, directions[0], members)
    if best is None:  # every active row holds one episode: nothing to split
        return episode_rows
    _, row, u, members = best
    projection = grads @ u
    # Episodes whose NLL rises fastest along u want c moved against u: they go to the new row.
    moves = members & (projection > projection[members].mean())
    with torch.no_grad():
        table[n_active] = table[row] - step * u
        table[row] += step * u
    return torch.where(moves, n_active, episode_rows)


@contextmanager
def _seeded(seed: int):
    """Seed torch's global generator (restored afterwards) and ask for deterministic kernels."""
    previous = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True)
        try:
            yield
        finally:
            torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])


def train(table: pd.DataFrame, *, algo: str = "stylebc", n_styles: int | None = None, config: TrainConfig | None = None, progress: bool = True) -> StyleBCModel:
    """Learn a Style BC (or, with ``algo="bc"``, a plain BC) policy from a validated trajectory table.

    With ``n_styles`` the driver ids are withheld from learning: N style vectors are shared by
    the episodes, each taking the one of Eq. 6. ``progress`` shows a bar with the epoch's loss.
    """
    config = config if config is not None else TrainConfig()
    if algo not in ALGOS:
        raise DriverstyleError(f"unknown algorithm {algo!r}; choose one of: {', '.join(ALGOS)}")
    if n_styles is not None and (algo != "stylebc" or isinstance(n_styles, bool) or not isinstance(n_styles, int) or n_styles < 1):
        raise DriverstyleError(f"n_styles={n_styles!r}: give a positive number of styles, and only with algo 'stylebc'")
    data = TrainingData.from_table(table, history=config.history)
    n_episodes = len(data.episode_keys)
    device = torch.device(config.device)

    with _seeded(config.seed):
        # Rows of C: one per driver; with n_styles, N shared by the episodes (Eq. 6), all starting
        # on row 0 (the other rows come into use by splitting during warm-up), or, with no more
        # episodes than styles, one per episode for good (the paper's N = number of episodes).
        unsupervised = n_styles is not None
        reselect = unsupervised and n_styles < n_episodes
        if not unsupervised:
            table_size, episode_rows = len(data.driver_ids), torch.as_tensor(data.episode_driver)
        else:
            table_size, episode_rows = n_styles, (torch.zeros(n_episodes, dtype=torch.int64) if reselect else torch.arange(n_episodes))
        n_active = 1 if reselect else table_size

        net = StyleBCNet(n_features=n_features(config.history), n_styles=table_size, config=config, with_style=algo == "stylebc")
        net.set_normalisation(data.obs, data.act)
        net.to(device)
        obs = net.normalise_obs(torch.as_tensor(data.obs, device=device))
        act = (torch.as_tensor(data.act, device=device) - net.act_mean) / net.act_std
        codes = torch.as_tensor(data.episode_codes, device=device)
        trainer = StyleBCTrainer(
            net=net,
            obs=obs,
            act=act,
            style_rows=episode_rows.to(device)[codes] if algo == "stylebc" else None,
            config=config,
            generator=torch.Generator().manual_seed(config.seed),
        )

        bar = tqdm(range(config.epochs), desc=f"train {algo}", unit="epoch", disable=not progress)
        for epoch in bar:
            if reselect:
                # Warm-up: one more row of C every warmup_epochs / N epochs. The episodes a split
                # hands to a new row stay there for an epoch, so the net learns to tell the two apart.
                split = n_active < n_styles and epoch >= n_active * config.warmup_epochs / n_styles
                while n_active < n_styles and epoch >= n_active * config.warmup_epochs / n_styles:
                    episode_rows = split_style(net, obs, act, codes, episode_rows, n_active, config.style_init_std)
                    n_active += 1
                if not split:
                    episode_rows = assign_episodes(style_errors(net, obs, act, codes, n_episodes)[:, :n_active])
                trainer.style_rows = episode_rows[codes]
            target_loss, style_loss = trainer.epoch()
            bar.set_postfix({"bc_nll": f"{target_loss:.3f}"} | ({} if style_loss is None else {"style_nll": f"{style_loss:.3f}"}))
        if reselect:
            episode_rows = assign_episodes(style_errors(net, obs, act, codes, n_episodes)[:, :n_active])

    net.to("cpu").eval()
    return StyleBCModel(
        algo=algo,
        config=config,
        net=net,
        driver_ids=data.driver_ids,
        driver_rows=_driver_rows(data, episode_rows.cpu().numpy(), net.style_table.num_embeddings if net.style_table is not None else 1, unsupervised),
        driver_styles=_driver_styles(table, data.driver_ids),
        dt=_time_step(table),
        idm_params=_idm_params(table),
        episode_rows={(d, e): int(r) for d, e, r in zip(data.episode_keys["driver_id"], data.episode_keys["episode_id"], episode_rows.cpu().numpy())} if unsupervised else {},
    )


def _driver_rows(data: TrainingData, episode_rows: np.ndarray, n_styles: int, unsupervised: bool) -> np.ndarray:
    """Row of C per driver: its own, or (n_styles) the row most of its episodes chose."""
    if not unsupervised:
        return np.arange(len(data.driver_ids), dtype=np.int64)
    votes = np.zeros((len(data.driver_ids), n_styles), dtype=np.int64)
    np.add.at(votes, (data.episode_driver, episode_rows), 1)
    return votes.argmax(axis=1).astype(np.int64)


def _driver_styles(table: pd.DataFrame, driver_ids: list[str]) -> dict[str, str | None]:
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
    """Each driver's ``idm_*`` columns (first row), for drivers that have them all."""
    columns = [c for c in IDM_COLUMNS if c in table.columns]
    if not columns:
        return {}
    first = table.assign(driver_id=table["driver_id"].astype(str)).groupby("driver_id")[columns].first().dropna()
    return {str(d): {c: float(v) for c, v in row.items()} for d, row in first.iterrows()}


def accel_rmse_per_driver(model: StyleBCModel, table: pd.DataFrame) -> dict[str, float]:
    """Open-loop accel RMSE (m/s²) of ``model`` on each driver's rows of ``table``, sorted by id.

    Each row is acted on as its own driver (bc: the one policy); a Style BC model raises
    :class:`UnknownDriverError` for a driver it does not know.
    """
    codes, drivers = pd.factorize(table["driver_id"].astype(str), sort=True)
    index = None if model.algo == "bc" else np.array([model.driver_index(d) for d in drivers], dtype=np.int64)[codes]
    predicted = model.act(features_from_table(table, history=model.config.history), index)
    error = (predicted - table["accel"].to_numpy(dtype=np.float64)) ** 2
    finite = np.isfinite(error)
    sums = np.bincount(codes[finite], weights=error[finite], minlength=len(drivers))
    counts = np.bincount(codes[finite], minlength=len(drivers))
    return {str(d): float(np.sqrt(s / c)) if c else float("nan") for d, s, c in zip(drivers, sums, counts)}
