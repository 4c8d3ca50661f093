"""Style BC networks, the trained model and its file.

Names follow the paper (Algorithm 1). The target policy π(a|s) is shared layers θ_target then
policy layers ω_target; it sees the state only and doubles as plain BC. The style policy
π(a|s,c) is shared layers θ_style (a soft copy of θ_target, never trained by gradient) then
policy layers ω_style fed with the shared features and a style vector c, a row of the N×d table
C. Both output a Gaussian (mean, log_std) over the acceleration, in normalised units: the
networks see ``(obs − obs_mean) / obs_std`` and predict ``(accel − act_mean) / act_std``.
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import nn

from driverstyle.learn.observation import FEATURE_NAMES, episode_codes, features_from_table, n_features
from driverstyle.table import atomic_write
from driverstyle.types import GAP_RANGE, DriverstyleError, ModelFileError, UnknownDriverError

FORMAT_TAG = "driverstyle-model"
FORMAT_VERSION = 1
#: Algorithms that learn from the table alone, and those that learn in the simulator (GAIL, InfoGAIL).
TABLE_ALGOS: tuple[str, ...] = ("stylebc", "bc")
ADVERSARIAL_ALGOS: tuple[str, ...] = ("gail", "infogail")
ALGOS: tuple[str, ...] = TABLE_ALGOS + ADVERSARIAL_ALGOS
#: Algorithms whose policy takes a style vector (InfoGAIL's latent codes play the role of styles).
STYLED_ALGOS: tuple[str, ...] = ("stylebc", "infogail")
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
#: Policy priors: "none" (the paper's network) or "idm" (IDM plus a bounded learned residual).
PRIORS: tuple[str, ...] = ("none", "idm")
#: Initial IDM parameters of the "idm" prior, Treiber & Kesting's highway values (learned from
#: there): desired speed v0 33.3 m/s, time headway T 1.5 s, jam gap s0 2 m, maximum accel a
#: 1 m/s², comfortable decel b 1.5 m/s² (acceleration exponent δ = 4, fixed).
IDM_PRIOR_INIT: tuple[float, ...] = (33.3, 1.5, 2.0, 1.0, 1.5)
IDM_PRIOR_DELTA = 4.0
PRIOR_MIN_GAP = 0.5  # m: the prior's interaction term divides by at least this gap (a closed gap reads 0.5 m)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Hyper-parameters of Style BC and BC. Defaults suit tables of a few to a few hundred drivers."""

    style_dim: int = 8  # d, length of a style vector c
    # Wide shared layers, a lighter policy head: θ is the state representation the paper has the
    # style policy borrow (it gets no backward pass there), so a Style BC step stays cheap next to
    # a BC step; a head narrower than 64 separates styles less reliably with n_styles.
    shared_sizes: tuple[int, ...] = (128, 128)  # widths of the shared layers θ (tanh), at least one
    policy_sizes: tuple[int, ...] = (64,)  # hidden widths of the policy layers ω, before the (mean, log_std) output
    k: float = 0.9  # Eq. 5: θ_style ← k·θ_style + (1−k)·θ_target each step; 0 copies, 1 freezes
    lr: float = 3e-3  # Adam learning rate of θ_target, ω_target and ω_style
    style_lr: float = 5e-2  # AdaGrad learning rate of the style vectors C (embeddings want a larger step)
    style_init_std: float = 0.1  # standard deviation of the random initial style vectors
    nll_beta: float = 1.0  # β of the β-NLL loss (0: plain Gaussian NLL); see beta_nll
    epochs: int = 40  # passes over the table
    warmup_epochs: int = 10  # n_styles only: first epochs with one vector per episode, before N are chosen among them
    # n_styles only: epochs between Eq. 6 re-selections. A net trained a while on one grouping
    # fits its majority before its exceptions, so Eq. 6 then moves the exceptions where they belong.
    reselect_epochs: int = 5
    restarts: int = 3  # n_styles only: independent runs (seeds seed, seed+1, …); the most likely grouping is kept
    batch_size: int = 256  # rows per minibatch
    history: int = 0  # previous rows of the episode in the observation
    # Safety by construction: every action is capped so that the follower's next speed is one it
    # could still stop from, after ``safe_reaction`` s, behind a leader braking at ``safe_decel``
    # (Krauss's safe speed). With safe_reaction ≥ dt a follower cannot close a gap faster than it
    # can stop, so leader replay never overlaps unless the leader brakes harder than that.
    safety: bool = True
    safe_decel: float = 4.0  # m/s², the leader's braking the follower must be able to match
    safe_reaction: float = 0.5  # s, the follower's reaction time in the safe speed (≥ dt)
    max_decel: float = 9.0  # m/s², the hardest a capped action brakes (SUMO's default emergencyDecel)
    # Shrinkage of a driver's action towards the population policy's, by the amount of data:
    # weight n / (n + shrink_rows) for a driver of n rows (see StyleBCModel.driver_weights); 0: none.
    shrink_rows: int = 0
    # Physics-informed policy (prior "idm"): the policy's mean acceleration is the IDM's (Treiber,
    # Hennecke & Helbing 2000) plus a learned residual of at most ``residual_bound``; the style
    # vector (style_dim 5) is the driver's log-ratios of the IDM parameters to the population's,
    # each within ±prior_bound, instead of an input of ω_style. "none": the paper's policy.
    prior: str = "none"
    residual_bound: float = 3.0  # m/s², the largest acceleration the network adds to the IDM's
    prior_bound: float = 1.0  # largest |log| ratio of a driver's IDM parameter to the population's
    log_std_min: float = -5.0  # clamp of the policy's log standard deviation, normalised accel units
    log_std_max: float = 2.0
    seed: int = 0  # seeds initialisation, shuffling and the warm-up's probes
    device: str = "cpu"

    def __post_init__(self) -> None:
        positive = ("style_dim", "epochs", "batch_size", "reselect_epochs", "restarts")
        bad = [f"{name}={getattr(self, name)!r}" for name in positive if not _is_int(getattr(self, name)) or getattr(self, name) < 1]
        bad += [f"{name}={getattr(self, name)!r}" for name in ("warmup_epochs", "history", "seed", "shrink_rows") if not _is_int(getattr(self, name)) or getattr(self, name) < 0]
        if not self.shared_sizes or not all(_is_int(s) and s > 0 for s in (*self.shared_sizes, *self.policy_sizes)):
            bad.append(f"shared_sizes={self.shared_sizes!r} policy_sizes={self.policy_sizes!r}")
        if not 0.0 <= self.k <= 1.0:
            bad.append(f"k={self.k!r} (must be in [0, 1])")
        if not (self.lr > 0 and self.style_lr > 0 and self.style_init_std >= 0):
            bad.append(f"lr={self.lr!r} style_lr={self.style_lr!r} style_init_std={self.style_init_std!r}")
        if not (self.safe_decel > 0 and self.safe_reaction > 0 and self.max_decel > 0):
            bad.append(f"safe_decel={self.safe_decel!r} safe_reaction={self.safe_reaction!r} max_decel={self.max_decel!r} (all must be positive)")
        if self.prior not in PRIORS:
            bad.append(f"prior={self.prior!r} (choose {' or '.join(PRIORS)})")
        elif self.prior == "idm" and self.style_dim != len(IDM_PRIOR_INIT):
            bad.append(f"style_dim={self.style_dim!r} with prior 'idm' (its style vector is the {len(IDM_PRIOR_INIT)} IDM parameters' log-ratios: use style_dim={len(IDM_PRIOR_INIT)}, or prior 'none' for the paper's network)")
        if not (self.residual_bound > 0 and self.prior_bound > 0):
            bad.append(f"residual_bound={self.residual_bound!r} prior_bound={self.prior_bound!r} (both must be positive)")
        if not self.log_std_min < self.log_std_max:
            bad.append(f"log_std range [{self.log_std_min}, {self.log_std_max}]")
        if bad:
            raise DriverstyleError(f"invalid training configuration: {'; '.join(bad)}")

    def to_dict(self) -> dict:
        """Plain str/int/float/list values, for the model file."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------


def mlp(in_size: int, sizes: tuple[int, ...], *, activate_last: bool) -> nn.Sequential:
    """Linear layers of the given widths with tanh between them (and after the last if asked)."""
    layers: list[nn.Module] = []
    for i, size in enumerate(sizes):
        layers.append(nn.Linear(in_size, size))
        if activate_last or i < len(sizes) - 1:
            layers.append(nn.Tanh())
        in_size = size
    return nn.Sequential(*layers)


def idm_prior_accel(speed, gap, relative_speed, log_params, *, max_decel: float):
    """The IDM acceleration (m/s², at least −``max_decel``) of the "idm" prior, in numpy or torch.

    ``speed`` m/s, ``gap`` m (GAP_RANGE without a leader: a free road, nearly), ``relative_speed``
    leader − follower m/s; ``log_params`` (..., 5): log of v0 m/s, T s, s0 m, a m/s², b m/s²."""
    xp = torch if isinstance(speed, torch.Tensor) else np
    v0, tau, s0, a, b = (xp.exp(log_params[..., i]) for i in range(5))
    dynamic = speed * tau - speed * relative_speed / (2.0 * xp.sqrt(a * b))
    s_star = s0 + xp.maximum(dynamic, 0.0 * dynamic)
    room = xp.maximum(gap, PRIOR_MIN_GAP + 0.0 * gap)
    accel = a * (1.0 - (speed / v0) ** IDM_PRIOR_DELTA - (s_star / room) ** 2)
    return xp.maximum(accel, -max_decel + 0.0 * accel)


class IDMPrior(nn.Module):
    """The "idm" prior: the population's IDM parameters; for a style policy, a style vector c is
    the driver's log-ratios of them (v0, T, s0, a, b), each bounded by ``prior_bound`` (tanh),
    so that c = 0 is the population and ``identify`` compares drivers by their IDM. It works on
    the networks' normalised units with the normalisation of the :class:`StyleBCNet` it belongs
    to, read from that network at every call (:meth:`use_normalisation`): one copy, so code that
    edits the network's statistics cannot leave the prior's stale."""

    def __init__(self, *, config: TrainConfig, styled: bool):
        super().__init__()
        self.log_params = nn.Parameter(torch.log(torch.tensor(IDM_PRIOR_INIT)))
        self.per_driver = styled  # a style policy's prior: c moves the parameters
        self.bound, self.max_decel = config.prior_bound, config.max_decel
        self._normalisation = None  # the owning network's StyleBCNet.normalisation (a bound method)

    def use_normalisation(self, normalisation) -> None:
        """Read the normalisation from ``normalisation()`` (a dict of obs_mean, obs_std, act_mean,
        act_std tensors, :meth:`StyleBCNet.normalisation`) at every call. A callable, not the
        tensors: ``.to(device)`` and ``load_state_dict`` replace or refill the network's buffers,
        and the prior must see the network's current ones."""
        self._normalisation = normalisation

    def normalisation(self) -> dict[str, torch.Tensor]:
        if self._normalisation is None:
            raise DriverstyleError("this idm prior belongs to no StyleBCNet: it has no normalisation to work in")
        return self._normalisation()

    @property
    def act_std(self) -> torch.Tensor:
        """The network's action standard deviation (m/s² per normalised unit)."""
        return self.normalisation()["act_std"]

    def driver_log_params(self, c: torch.Tensor | None) -> torch.Tensor:
        """Log IDM parameters, (5,) for the population or (n, 5) for style vectors ``c``."""
        if c is None or not self.per_driver:
            return self.log_params
        return self.log_params + self.bound * torch.tanh(c / self.bound)

    def forward(self, x: torch.Tensor, c: torch.Tensor | None) -> torch.Tensor:
        """The prior's acceleration in normalised units, for normalised observations ``x``."""
        norm = self.normalisation()
        raw = x[..., :3] * norm["obs_std"][:3] + norm["obs_mean"][:3]  # speed, gap, relative speed of the current row
        accel = idm_prior_accel(raw[..., 0], raw[..., 1], raw[..., 2], self.driver_log_params(c), max_decel=self.max_decel)
        return (accel - norm["act_mean"]) / norm["act_std"]


def bounded(residual, bound):
    """``bound``·tanh(residual / bound): about ``residual`` when small, never beyond ±``bound``."""
    xp = torch if isinstance(residual, torch.Tensor) else np
    return bound * xp.tanh(residual / bound)


class _GaussianPolicy(nn.Module):
    """Shared layers θ then policy layers ω with a (mean, log_std) output; with the "idm"
    prior, the mean is the prior's plus ω's output bounded by ``residual_bound``."""

    def __init__(self, *, n_features: int, extra_inputs: int, config: TrainConfig, styled: bool = False):
        super().__init__()
        self.shared = mlp(n_features, config.shared_sizes, activate_last=True)
        self.policy = mlp(config.shared_sizes[-1] + extra_inputs, (*config.policy_sizes, 2), activate_last=False)
        self.log_std_range = (config.log_std_min, config.log_std_max)
        self.prior = IDMPrior(config=config, styled=styled) if config.prior == "idm" else None
        self.residual_bound = config.residual_bound  # m/s²

    def omega(self) -> list[nn.Parameter]:
        """The policy layers' parameters ω (the prior's included): what the head's optimiser trains."""
        return list(self.policy.parameters()) + ([] if self.prior is None else list(self.prior.parameters()))

    def head(self, features: torch.Tensor, obs: torch.Tensor | None = None, c: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.policy(features).unbind(-1)
        if self.prior is not None:
            mean = bounded(mean, self.residual_bound / self.prior.act_std) + self.prior(obs, c)
        return mean, log_std.clamp(*self.log_std_range)


class TargetPolicy(_GaussianPolicy):
    """π(a|s): θ_target → ω_target. Its input is the state only."""

    def __init__(self, *, n_features: int, config: TrainConfig):
        super().__init__(n_features=n_features, extra_inputs=0, config=config)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head(self.shared(obs), obs)


class StylePolicy(_GaussianPolicy):
    """π(a|s,c): θ_style → ω_style([shared features, c]); with the "idm" prior, c sets the
    driver's IDM parameters and ω_style (the residual) sees the shared features only."""

    def __init__(self, *, n_features: int, config: TrainConfig):
        super().__init__(n_features=n_features, extra_inputs=config.style_dim if config.prior == "none" else 0, config=config, styled=True)

    def forward(self, obs: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.styled(self.shared(obs), c, obs)

    def styled(self, features: torch.Tensor, c: torch.Tensor, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ω_style on shared features already computed (``obs``: the normalised observations they came from)."""
        if self.prior is not None:
            return self.head(features, obs, c)
        return self.head(torch.cat([features, c], dim=-1))


def gaussian_nll(mean: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample negative log-likelihood of ``target`` under N(mean, exp(log_std)²), nats."""
    return 0.5 * ((target - mean) * torch.exp(-log_std)) ** 2 + log_std + _HALF_LOG_2PI


def beta_nll(mean: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor, beta: float) -> torch.Tensor:
    """The training loss D: the Gaussian NLL weighted per sample by σ^(2β), σ not differentiated
    (β-NLL, Seitzer et al., ICLR 2022). With β = 0 it is the plain NLL, which lets a network
    explain the rare hard rows (a keep_speed driver braking from 25 m/s, a cut-in) by a wide σ
    instead of fitting their mean; measured on 3 styles × 4 drivers, plain NLL left Style BC's
    accel RMSE at 0.52 m/s² against 0.09 m/s² with β = 1, whose mean gradient is MSE's."""
    weight = torch.exp(2.0 * beta * log_std.detach())
    return weight * gaussian_nll(mean, log_std, target)


def safe_accel(speed, gap, leader_speed, *, dt: float, decel: float, reaction: float):
    """The largest acceleration (m/s²) after which the follower can still stop behind its leader:
    Krauss's safe speed v_safe = −b·τ + √((b·τ)² + v_l² + 2·b·gap) (b ``decel`` m/s², τ
    ``reaction`` s) as the next speed. numpy arrays or torch tensors; +inf without a leader
    (a NaN leader speed or a gap beyond GAP_RANGE)."""
    xp = torch if isinstance(speed, torch.Tensor) else np
    bt = decel * reaction
    has_leader = (gap < GAP_RANGE) & (leader_speed == leader_speed)  # NaN ≠ NaN
    lead = xp.where(has_leader, leader_speed, 0.0 * speed)
    room = xp.where(has_leader, gap, 0.0 * speed).clip(min=0.0)
    v_safe = xp.sqrt(bt * bt + lead * lead + 2.0 * decel * room) - bt
    return xp.where(has_leader, (v_safe - speed) / dt, xp.inf + 0.0 * speed)


def row_state(features):
    """(speed, gap, leader speed) of the current row of observations (see observation.py)."""
    speed, gap, relative = features[..., 0], features[..., 1], features[..., 2]
    return speed, gap, speed + relative


#: Driver index of a driver the model does not know: driven by the population (target) policy.
POPULATION = -1


def blended_policy(net: "StyleBCNet", x: torch.Tensor, rows: torch.Tensor | None, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised (mean, log_std) for normalised observations ``x``: the target policy moved by
    ``weights`` (per row, 0…1) towards the style policy with rows ``rows`` of C."""
    if rows is None or net.style is None or not bool((weights > 0).any()):
        return net.target(x)
    style = net.style(x, net.style_table(rows))
    if bool((weights == 1).all()):
        return style
    target = net.target(x)
    return tuple(t + weights * (s - t) for t, s in zip(target, style))


class StyleBCNet(nn.Module):
    """Target policy, style policy, style table C and the normalisation, in one module.

    A ``bc`` net has the target policy only. θ_style starts as a copy of θ_target and has
    ``requires_grad`` off: it moves only by the soft update of Eq. 5.
    """

    def __init__(self, *, n_features: int, n_styles: int, config: TrainConfig, with_style: bool):
        super().__init__()
        self.target = TargetPolicy(n_features=n_features, config=config)
        self.style: StylePolicy | None = None
        self.style_table: nn.Embedding | None = None
        if with_style:
            self.style = StylePolicy(n_features=n_features, config=config)
            self.style.shared.load_state_dict(self.target.shared.state_dict())
            self.style.shared.requires_grad_(False)
            self.style_table = nn.Embedding(n_styles, config.style_dim)
            nn.init.normal_(self.style_table.weight, std=config.style_init_std)
        self.register_buffer("obs_mean", torch.zeros(n_features))
        self.register_buffer("obs_std", torch.ones(n_features))
        self.register_buffer("act_mean", torch.zeros(()))
        self.register_buffer("act_std", torch.ones(()))
        for policy in (self.target, self.style):
            if policy is not None and policy.prior is not None:
                policy.prior.use_normalisation(self.normalisation)

    def normalisation(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name) for name in ("obs_mean", "obs_std", "act_mean", "act_std")}

    def set_normalisation(self, obs: np.ndarray, act: np.ndarray) -> None:
        """Mean and standard deviation of the training features and accelerations."""
        for name, values in (("obs", obs), ("act", act)):
            std = values.std(axis=0)
            getattr(self, f"{name}_mean").copy_(torch.as_tensor(values.mean(axis=0)))
            # A constant feature (e.g. has_leader on a table without free road) is left as is.
            getattr(self, f"{name}_std").copy_(torch.as_tensor(np.where(std > 1e-6, std, 1.0)))

    def normalise_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def predict(self, obs: torch.Tensor, rows: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised (mean, log_std) for raw observations; ``rows`` of C, or None for the target policy."""
        x = self.normalise_obs(obs)
        if rows is None or self.style is None:
            return self.target(x)
        return self.style(x, self.style_table(rows))


def style_errors(style: StylePolicy, vectors: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, codes: torch.Tensor, n_episodes: int, *, metric: str = "nll") -> torch.Tensor:
    """Mean error of every episode under every style vector, shape (E, len(vectors)) (Eq. 6's criterion).

    ``obs`` and ``act`` are normalised; ``codes`` gives each row's episode. ``metric`` "nll" is
    the Gaussian negative log-likelihood (nats per row), "mse" the squared error of the mean.
    """
    if metric not in ("nll", "mse"):
        raise DriverstyleError(f"unknown error metric {metric!r}; choose nll or mse")
    totals = torch.zeros(len(vectors), n_episodes, device=vectors.device)
    with torch.no_grad():
        features = style.shared(obs)
        for row, c in enumerate(vectors):  # one pass over the data per style vector
            mean, log_std = style.styled(features, c.expand(len(features), -1), obs)
            error = gaussian_nll(mean, log_std, act) if metric == "nll" else (mean - act) ** 2
            totals[row].index_add_(0, codes, error)
    counts = torch.bincount(codes, minlength=n_episodes)
    return (totals / counts).T  # NaN for an episode without rows


# --------------------------------------------------------------------------------------------
# The trained model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, eq=False)
class StyleBCModel:
    """A trained Style BC or BC policy and what it knows about the drivers it learned from.

    ``driver_rows[i]`` is the row of C that drives ``driver_ids[i]``: the driver's own vector
    when driver ids were known, the vector most of its episodes chose (Eq. 6) with ``n_styles``.
    """

    algo: str  # one of ALGOS
    config: TrainConfig
    net: StyleBCNet
    driver_ids: list[str]
    driver_rows: np.ndarray  # int, one per driver id
    driver_styles: dict[str, str | None]  # majority of the table's ``style`` column per driver
    dt: float  # s, the table's time step
    idm_params: dict[str, dict[str, float]]  # driver id → its ``idm_*`` columns, when the table had them
    episode_rows: dict[tuple[str, str], int] = field(default_factory=dict)  # n_styles only: (driver_id, episode_id) → row of C
    # Per driver, how far its action moves from the population (target) policy's towards its own
    # style policy's: a = a_target + w·(a_style − a_target). 1 for a driver with plenty of data;
    # less for one with little (shrinkage, see train.py); a driver the model does not know is
    # driven by the population policy (w = 0). None: 1 for every driver.
    driver_weights: np.ndarray | None = None
    #: sha256 of the training table (driverstyle.table.table_sha256); None for files written before it was kept.
    table_sha256: str | None = None
    finetune_config: dict | None = None  # the closed-loop fine-tuning's settings, when it had one
    #: m/s, V_ref: the speed limit of the road the training table was recorded on (its
    #: ``reference_speed`` column, when one value for all rows), which simulate's speed-limit
    #: transfer is relative to (driverstyle.desired_speed). None: unknown (older files, tables without it).
    reference_speed: float | None = None

    def __post_init__(self) -> None:
        if self.driver_weights is None:
            object.__setattr__(self, "driver_weights", np.ones(len(self.driver_ids)))
        weights = np.asarray(self.driver_weights, dtype=np.float64)
        if weights.shape != (len(self.driver_ids),) or not np.all((weights >= 0) & (weights <= 1)):
            raise DriverstyleError(f"driver_weights must be one value in [0, 1] per driver ({len(self.driver_ids)}); got shape {weights.shape}")
        object.__setattr__(self, "driver_weights", weights)
        if self.reference_speed is not None and not (math.isfinite(self.reference_speed) and self.reference_speed > 0):
            raise DriverstyleError(f"reference_speed={self.reference_speed!r} must be a positive speed in m/s, or None")

    @property
    def uses_styles(self) -> bool:
        """Whether the policy takes a style vector (stylebc, infogail) or not (bc, gail)."""
        return self.algo in STYLED_ALGOS

    @property
    def n_features(self) -> int:
        return int(self.net.obs_mean.numel())

    @property
    def n_styles(self) -> int:
        """N, the rows of the style table (0 for bc)."""
        return 0 if self.net.style_table is None else int(self.net.style_table.num_embeddings)

    @property
    def style_vectors(self) -> np.ndarray:
        """The style table C, float32 N×d (0×d for bc)."""
        if self.net.style_table is None:
            return np.zeros((0, self.config.style_dim), dtype=np.float32)
        return self.net.style_table.weight.detach().cpu().numpy().copy()

    def driver_index(self, driver_id: str) -> int:
        """Position of ``driver_id`` in :attr:`driver_ids`."""
        try:
            return self.driver_ids.index(str(driver_id))
        except ValueError:
            shown = ", ".join(self.driver_ids[:20]) + (", …" if len(self.driver_ids) > 20 else "")
            raise UnknownDriverError(f"unknown driver {driver_id!r}; the model knows {len(self.driver_ids)}: {shown}") from None

    def knows(self, driver_id: str) -> bool:
        """Whether the model has a style vector of its own for ``driver_id``."""
        return str(driver_id) in self._positions

    @property
    def _positions(self) -> dict[str, int]:
        cached = self.__dict__.get("_position_cache")
        if cached is None or len(cached) != len(self.driver_ids):
            cached = {d: i for i, d in enumerate(self.driver_ids)}
            self.__dict__["_position_cache"] = cached
        return cached

    def lookup(self, driver_ids) -> np.ndarray:
        """Index of each id in :attr:`driver_ids`, :data:`POPULATION` (−1) for a driver the model
        does not know (driven by the population policy)."""
        positions = self._positions
        return np.array([positions.get(str(d), POPULATION) for d in driver_ids], dtype=np.int64)

    def checked_index(self, driver_index, n: int) -> np.ndarray:
        """``driver_index`` (per row, or one for all) as ``n`` driver indices; raises
        :class:`UnknownDriverError` for an index the model does not have."""
        index = np.broadcast_to(np.asarray(driver_index, dtype=np.int64), (n,))
        if len(index) and (index.min() < POPULATION or index.max() >= len(self.driver_ids)):
            outside = index[(index < POPULATION) | (index >= len(self.driver_ids))]
            raise UnknownDriverError(f"driver index {int(outside[0])} is outside 0..{len(self.driver_ids) - 1} (the model knows {len(self.driver_ids)} drivers; {POPULATION} is the population)")
        return index

    def blend(self, driver_index, n: int) -> tuple[torch.Tensor | None, np.ndarray]:
        """Rows of C and blend weights (see :attr:`driver_weights`) for ``n`` vehicles: ``(None,
        zeros)`` without styles; a :data:`POPULATION` index takes weight 0."""
        if driver_index is None or not self.uses_styles:
            return None, np.zeros(n)
        index = self.checked_index(driver_index, n)
        known = index >= 0
        safe = np.where(known, index, 0)
        return torch.as_tensor(self.driver_rows[safe]), np.where(known, self.driver_weights[safe], 0.0)

    def act(self, features: np.ndarray, driver_index: np.ndarray | int | None = None, sample: bool = False, rng: np.random.Generator | None = None) -> np.ndarray:
        """Accelerations (m/s², float64, one per row of ``features``) in one forward pass.

        ``driver_index`` (per row, or one for all) picks each vehicle's driver; None, a
        :data:`POPULATION` index or a model without styles (bc, gail) uses the style-free target
        policy (for infogail: its BC start). The mean action unless ``sample``, which draws
        from the policy's Gaussian with ``rng``; either way capped by :func:`safe_accel` when the
        model was trained with ``safety``.
        """
        obs = self.observations(features)
        rows, weights = self.blend(driver_index, len(obs))
        device = self.net.obs_mean.device
        with torch.no_grad():
            x = self.net.normalise_obs(torch.from_numpy(obs).to(device))
            mean, log_std = blended_policy(self.net, x, rows, torch.as_tensor(weights, dtype=x.dtype))
            if sample:
                rng = rng if rng is not None else np.random.default_rng()
                noise = torch.as_tensor(rng.standard_normal(len(obs)), dtype=mean.dtype, device=device)
                mean = mean + noise * log_std.exp()
            accel = (mean * self.net.act_std + self.net.act_mean).cpu().numpy().astype(np.float64)
        return self.cap(obs, accel)

    def observations(self, features) -> np.ndarray:
        """``features`` as the float32 (n, n_features) array the policy takes (one row: one vehicle)."""
        obs = np.asarray(features, dtype=np.float32)
        obs = obs[None, :] if obs.ndim == 1 else obs  # one vehicle
        if obs.ndim != 2 or obs.shape[1] != self.n_features:
            raise DriverstyleError(f"features must have {self.n_features} columns ({', '.join(FEATURE_NAMES)} × {self.config.history + 1} rows); got shape {np.shape(features)}")
        return obs

    def safe_bound(self, features: np.ndarray) -> np.ndarray | None:
        """The safety cap's bound (m/s², per row of ``features``): :func:`safe_accel` on the
        current rows, at least −``max_decel``; None without ``safety``."""
        if not self.config.safety:
            return None
        bound = safe_accel(*row_state(np.asarray(features, dtype=np.float64)), dt=self.dt, decel=self.config.safe_decel, reaction=self.config.safe_reaction)
        return np.maximum(bound, -self.config.max_decel)

    def cap(self, features: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """``accel`` capped by :meth:`safe_bound` (with ``safety``), never braking harder than ``max_decel``."""
        bound = self.safe_bound(features)
        return accel if bound is None else np.maximum(np.minimum(accel, bound), -self.config.max_decel)

    def act_rows(self, table: pd.DataFrame, driver_id: str | None) -> np.ndarray:
        """Open-loop accelerations (m/s²) on a table's rows, as driver ``driver_id`` (ignored by
        bc; a driver the model does not know takes the population policy)."""
        index = None if not self.uses_styles or driver_id is None else self.lookup([driver_id])[0]
        return self.act(features_from_table(table, history=self.config.history), index)

    def episode_errors(self, table: pd.DataFrame, *, metric: str = "nll") -> pd.DataFrame:
        """Mean error of every episode of ``table`` under every style vector (Eq. 6's criterion).

        Index: (driver_id, episode_id); columns: rows 0..N-1 of C. "nll": Gaussian negative
        log-likelihood of the recorded accel, nats per row; "mse": squared error of the mean
        action, (m/s²)². Lower is better.
        """
        if self.net.style is None:
            raise DriverstyleError(f"a {self.algo} model has no style vectors to compare episodes with; train with --algo stylebc")
        codes, keys = episode_codes(table)
        accel = table["accel"].to_numpy(dtype=np.float32)
        known = np.isfinite(accel)
        obs = self.net.normalise_obs(torch.as_tensor(features_from_table(table, history=self.config.history)[known]))
        act = (torch.as_tensor(accel[known]) - self.net.act_mean) / self.net.act_std
        errors = style_errors(self.net.style, self.net.style_table.weight, obs, act, torch.as_tensor(codes[known]), len(keys), metric=metric)
        # Back to physical units: log-density gains log(act_std), squared error scales by act_std².
        errors = errors + torch.log(self.net.act_std) if metric == "nll" else errors * self.net.act_std**2
        return pd.DataFrame(errors.numpy(), index=pd.MultiIndex.from_frame(keys), columns=range(self.n_styles))

    def select_styles(self, table: pd.DataFrame) -> pd.Series:
        """Eq. 6: the row of C with the highest likelihood for each episode of ``table``."""
        errors = self.episode_errors(table)
        return pd.Series(errors.to_numpy().argmin(axis=1), index=errors.index, name="style_row")


# --------------------------------------------------------------------------------------------
# The model file
# --------------------------------------------------------------------------------------------


def save(model: StyleBCModel, path: str | os.PathLike) -> None:
    """Write ``model`` to ``path`` atomically: one torch file of plain tensors, str, int, float, list and dict."""
    net = model.net
    cpu = lambda state: {k: v.detach().cpu().clone() for k, v in state.items()}  # noqa: E731
    payload = {
        "format": FORMAT_TAG,
        "version": FORMAT_VERSION,
        "algo": model.algo,
        "config": model.config.to_dict(),
        "n_features": model.n_features,
        "feature_names": list(FEATURE_NAMES),
        "weights": {"target": cpu(net.target.state_dict()), "style": {} if net.style is None else cpu(net.style.state_dict())},
        "style_table": torch.from_numpy(model.style_vectors),
        "normalisation": cpu(net.normalisation()),
        "driver_ids": list(model.driver_ids),
        "driver_rows": [int(r) for r in model.driver_rows],
        "driver_styles": dict(model.driver_styles),
        "episode_rows": [[d, e, int(r)] for (d, e), r in model.episode_rows.items()],
        "dt": float(model.dt),
        "idm_params": {d: {k: float(v) for k, v in p.items()} for d, p in model.idm_params.items()},
        "driver_weights": [float(w) for w in model.driver_weights],
        "table_sha256": model.table_sha256,
        "finetune_config": None if model.finetune_config is None else dict(model.finetune_config),
        "reference_speed": model.reference_speed,
    }
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


class _Damaged(Exception):
    """A model file with the driverstyle tag whose content does not fit together."""


def load(path: str | os.PathLike) -> StyleBCModel:
    """Read a model written by :func:`save`; anything else raises :class:`ModelFileError`."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file; write one with `driverstyle train TABLE --out {path.name}`")
    # torch.save writes a zip archive; anything else (text, random bytes) is named as such here,
    # rather than by torch's multi-line advice about weights_only.
    if not zipfile.is_zipfile(path):
        raise ModelFileError(f"{path}: not a driverstyle model file (not the zip archive `driverstyle train` writes)")
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception:  # noqa: BLE001 - torch raises many kinds for foreign zips and pickled objects
        raise ModelFileError(f"{path}: not a driverstyle model file (a zip archive that is not plain torch tensors); "
                             "give a file written by `driverstyle train`") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_TAG:
        raise ModelFileError(f"{path}: not a driverstyle model (no {FORMAT_TAG!r} tag); give a file written by `driverstyle train`")
    if payload.get("version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: driverstyle model format version {payload.get('version')!r}, but this driverstyle reads version {FORMAT_VERSION}; retrain it with `driverstyle train`"
        )
    try:
        return _model_from_payload(payload)
    except (_Damaged, DriverstyleError, KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        reason = f"missing {exc}" if isinstance(exc, KeyError) else _one_line(exc)
        raise ModelFileError(f"{path}: damaged driverstyle model ({reason}); retrain it with `driverstyle train`") from None


def _model_from_payload(payload: dict) -> StyleBCModel:
    algo = _typed(payload, "algo", str)
    if algo not in ALGOS:
        raise _Damaged(f"unknown algo {algo!r}")
    config_values = _typed(payload, "config", dict)
    # Hyper-parameters added since the file was written take their defaults; a different
    # architecture shows up below, as weights that do not fit.
    config = TrainConfig.from_dict({f.name: config_values[f.name] for f in fields(TrainConfig) if f.name in config_values})
    n_in = _typed(payload, "n_features", int)
    if n_in != n_features(config.history):
        raise _Damaged(f"n_features={n_in} does not match history={config.history}")
    style_table = _typed(payload, "style_table", torch.Tensor)
    driver_ids = _typed(payload, "driver_ids", list)
    driver_rows = np.asarray(_typed(payload, "driver_rows", list), dtype=np.int64)
    n_styles = style_table.shape[0] if style_table.ndim == 2 else -1
    styled = algo in STYLED_ALGOS
    if styled and (style_table.shape != (n_styles, config.style_dim) or n_styles < 1):
        raise _Damaged(f"style table of shape {tuple(style_table.shape)}")
    if len(driver_rows) != len(driver_ids) or not all(isinstance(d, str) for d in driver_ids) or (styled and len(driver_rows) and not 0 <= driver_rows.min() <= driver_rows.max() < n_styles):
        raise _Damaged("driver ids and style rows do not match")
    dt = _typed(payload, "dt", float)
    if not math.isfinite(dt) or dt <= 0:
        raise _Damaged(f"dt={dt}")

    net = StyleBCNet(n_features=n_in, n_styles=max(n_styles, 0), config=config, with_style=styled)
    weights = _typed(payload, "weights", dict)
    net.target.load_state_dict(_without_prior_copy(weights["target"]))
    if net.style is not None:
        net.style.load_state_dict(_without_prior_copy(weights["style"]))
        net.style_table.weight.data.copy_(style_table)
    normalisation = _typed(payload, "normalisation", dict)
    for name, buffer in net.normalisation().items():
        value = normalisation[name]
        if not isinstance(value, torch.Tensor) or value.shape != buffer.shape:
            raise _Damaged(f"normalisation {name}")
        buffer.copy_(value)
    episode_rows = {(str(d), str(e)): int(r) for d, e, r in _typed(payload, "episode_rows", list)}
    return StyleBCModel(
        algo=algo,
        config=config,
        net=net,
        driver_ids=list(driver_ids),
        driver_rows=driver_rows,
        driver_styles=dict(_typed(payload, "driver_styles", dict)),
        dt=dt,
        idm_params=dict(_typed(payload, "idm_params", dict)),
        episode_rows=episode_rows,
        driver_weights=np.asarray(payload.get("driver_weights", [1.0] * len(driver_ids)), dtype=np.float64),
        table_sha256=_table_hash(payload.get("table_sha256")),  # absent from older files: None
        finetune_config=payload.get("finetune_config"),
        reference_speed=_reference_speed(payload.get("reference_speed")),  # absent from older files: None
    )


#: Keys of the copy of the normalisation that files written before the prior read the network's
#: own (driverstyle 5d1b9b2 and earlier) hold among a policy's weights. They always equalled the
#: file's ``normalisation`` (set together by set_normalisation), which is the one kept.
_OLD_PRIOR_COPY = tuple(f"prior.{name}" for name in ("obs_mean", "obs_std", "act_mean", "act_std"))


def _without_prior_copy(state: dict) -> dict:
    return {k: v for k, v in state.items() if k not in _OLD_PRIOR_COPY}


def _table_hash(value) -> str | None:
    if value is not None and not (isinstance(value, str) and len(value) == 64):
        raise _Damaged(f"table_sha256 is {value!r}, not a sha256 hex digest")
    return value


def _reference_speed(value) -> float | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise _Damaged(f"reference_speed is {value!r}, not a speed in m/s")
    return None if value is None else float(value)


def _typed(payload: dict, key: str, kind: type):
    value = payload[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise _Damaged(f"{key} is {type(value).__name__}, not {kind.__name__}")
    return value


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 160 else text[:157] + "..."


class MeanPolicy:
    """The mean action of a model, :meth:`StyleBCModel.act` without ``sample`` (the same numbers
    to ~1e-6 m/s²), for a simulator controller that calls it every step.

    ``act`` pays torch's module machinery on every call, most of its cost at a few dozen rows;
    here the layers are plain float32 tensors and what depends only on the driver is computed
    once per model rather than per call or per vehicle: each driver's blend weight, and its style
    head's bias. The style policy's first head layer acts on [shared features, c], and c is
    constant per driver, so ``W_c·c + b`` is one bias row per driver: the style head is a plain
    matmul plus a gathered bias row. The target policy runs only when some row has weight < 1,
    the style policy only when some row has weight > 0, and of the last layer only the mean
    column. Vehicles come and go, so the driver index is given per call (or once, for a fixed
    set).
    """

    def __init__(self, model: StyleBCModel, driver_index: np.ndarray | int | None = None) -> None:
        net = model.net
        plain = lambda t: t.detach().to("cpu", torch.float32).clone()  # noqa: E731
        linears = lambda *seqs: [(plain(m.weight).T.contiguous(), plain(m.bias)) for seq in seqs for m in seq if isinstance(m, nn.Linear)]  # noqa: E731
        self.model = model
        self.driver_index = driver_index
        self.target = self._mean_only(linears(net.target.shared, net.target.policy))
        self.style = None
        if model.uses_styles and net.style is not None:
            layers = linears(net.style.shared, net.style.policy)
            self.head = len(layers) - sum(isinstance(m, nn.Linear) for m in net.style.policy)  # the layer fed with [features, c]
            w, b = layers[self.head]
            codes = plain(net.style_table.weight)[torch.as_tensor(model.driver_rows, dtype=torch.long)]
            # With the idm prior c does not enter the head: every driver's bias is b.
            width = w.shape[0] - (model.config.style_dim if net.style.prior is None else 0)
            layers[self.head] = (w[:width].contiguous(), b)
            # One row per driver, and a last one for POPULATION (−1 indexes it; its weight is 0).
            bias = torch.cat([torch.addmm(b, codes, w[width:]) if net.style.prior is None else b.expand(len(codes), -1), b[None, :]]).numpy()
            self.style = self._mean_only(layers)
            self.style_bias = np.ascontiguousarray(bias[:, :1] if self.head == len(layers) - 1 else bias)
            self.weights = np.append(model.driver_weights, 0.0).astype(np.float32)
        self.obs_mean, self.obs_std = plain(net.obs_mean), plain(net.obs_std)
        self.act_mean, self.act_std = plain(net.act_mean), plain(net.act_std)
        # The idm prior: the population's log IDM parameters, and each driver's (a last row for POPULATION).
        self.prior = None
        if net.target.prior is not None:
            with torch.no_grad():
                drivers = None if self.style is None else net.style.prior.driver_log_params(codes)
                own = None if drivers is None else torch.cat([drivers, net.style.prior.log_params[None, :]])
            self.prior = {"target": plain(net.target.prior.log_params), "style": None if own is None else plain(own).numpy()}

    def _accel(self, mean: torch.Tensor, obs: torch.Tensor, which: str, index: np.ndarray | None = None) -> torch.Tensor:
        """One policy's acceleration (m/s²) from its normalised mean output (with the idm prior:
        the residual, bounded, plus the prior's IDM acceleration)."""
        if self.prior is None:
            return mean * self.act_std + self.act_mean
        config = self.model.config
        log_params = self.prior[which] if which == "target" else torch.from_numpy(self.prior["style"][index])
        idm = idm_prior_accel(obs[:, 0], obs[:, 1], obs[:, 2], log_params, max_decel=config.max_decel)
        return bounded(mean * self.act_std, config.residual_bound) + idm

    @staticmethod
    def _mean_only(layers: list) -> list:
        w, b = layers[-1]
        return [*layers[:-1], (w[:, :1].contiguous(), b[:1].contiguous())]  # (mean, log_std) → mean

    @staticmethod
    def _run(layers: list, x: torch.Tensor, row_bias: torch.Tensor | None = None, at: int = -1) -> torch.Tensor:
        """The mean output of linear layers with tanh between; layer ``at`` takes ``row_bias``."""
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            x = torch.addmm(row_bias if i == at else b, x, w)
            if i < last:
                x.tanh_()
        return x[:, 0]

    def __call__(self, features: np.ndarray, driver_index: np.ndarray | int | None = None) -> np.ndarray:
        """Accelerations (m/s², float64) for ``features``; ``driver_index`` per row (or one for
        all; None: the one given at construction), as in :meth:`StyleBCModel.act`."""
        obs = self.model.observations(features)
        index = self.driver_index if driver_index is None else driver_index
        # One thread: with more, they spin-wait for each other on every matmul of a step
        # (measured 100x slower at 30 rows on a busy 2-core machine).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                raw = torch.from_numpy(obs)
                x = (raw - self.obs_mean) / self.obs_std
                if self.style is None or index is None:
                    accel = self._accel(self._run(self.target, x), raw, "target")
                else:
                    index = self.model.checked_index(index, len(obs))
                    weights = self.weights[index]
                    accel = None
                    if (weights > 0).any():
                        accel = self._accel(self._run(self.style, x, torch.from_numpy(self.style_bias[index]), self.head), raw, "style", index)
                    if accel is None or not (weights == 1).all():
                        target = self._accel(self._run(self.target, x), raw, "target")
                        accel = target if accel is None else target + torch.from_numpy(weights) * (accel - target)
                accel = accel.numpy().astype(np.float64)
        finally:
            torch.set_num_threads(threads)
        return self.model.cap(obs, accel)
