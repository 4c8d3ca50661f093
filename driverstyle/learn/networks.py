"""Style BC's networks: the policies, the IDM prior, the losses and the safety cap.

Names follow the paper (Algorithm 1). The target policy π(a|s) is shared layers θ_target then
policy layers ω_target; it sees the state only and doubles as plain BC. The style policy
π(a|s,c) is shared layers θ_style (a soft copy of θ_target, never trained by gradient) then
policy layers ω_style fed with the shared features and a style vector c, a row of the N×d table
C. Both output a Gaussian (mean, log_std) over the acceleration, in normalised units: the
networks see ``(obs − obs_mean) / obs_std`` and predict ``(accel − act_mean) / act_std``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from driverstyle.lane_safety import array_module
from driverstyle.learn.config import IDM_PRIOR_INIT, LANE_STYLE_DIM, TrainConfig
from driverstyle.learn.observation import LANE_CLASSES, LANE_INCENTIVE_NAMES, LANE_INPUT_COLUMNS, lane_head_inputs, own_lane_gains
from driverstyle.types import GAP_RANGE, DriverstyleError

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
IDM_PRIOR_DELTA = 4.0
PRIOR_MIN_GAP = 0.5  # m: the prior's interaction term divides by at least this gap (a closed gap reads 0.5 m)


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
        c = c[..., :len(IDM_PRIOR_INIT)]  # entries past the IDM's are the lane-change head's alone
        return self.log_params + bounded(c, self.bound)

    def current_row(self, x: torch.Tensor) -> torch.Tensor:
        """The current row's raw speed (m/s), gap (m), relative speed (m/s) and has_leader, (..., 4),
        of normalised observations ``x``."""
        norm = self.normalisation()
        return x[..., :4] * norm["obs_std"][:4] + norm["obs_mean"][:4]

    def forward(self, x: torch.Tensor, c: torch.Tensor | None) -> torch.Tensor:
        """The prior's acceleration in normalised units, for normalised observations ``x``."""
        norm, raw = self.normalisation(), self.current_row(x)
        accel = idm_prior_accel(raw[..., 0], raw[..., 1], raw[..., 2], self.driver_log_params(c), max_decel=self.max_decel)
        return (accel - norm["act_mean"]) / norm["act_std"]


#: Initial values of the lane-change head's "mobil" prior (learned from there, chosen up front,
#: between the built-in styles' and of MOBIL's usual magnitudes): politeness p 0.3, threshold
#: Δa_th 0.2 m/s², keep-right bias Δa_bias 0.1 m/s², sharpness κ 5 per m/s² of incentive margin,
#: and the log-odds of a change against keeping where the incentive is clear, log(0.1 / 0.9):
#: a decision a second, at 0.1-s steps.
MOBIL_PRIOR_INIT = {"politeness": 0.3, "threshold": 0.2, "right_bias": 0.1, "sharpness": 5.0, "log_odds": math.log(0.1 / 0.9)}
#: Largest move of a driver's politeness (in logits), log threshold and bias (m/s²) from the
#: population's by c's lane entries (tanh): politeness 0.1 against the initial 0.3 is −1.35 logits.
MOBIL_PRIOR_BOUND = 3.0


class MobilPrior(nn.Module):
    """The lane-change head's "mobil" prior: MOBIL's incentive criterion as log-odds of a change.

    Per side, the incentive margin m = g_own + p·g_follower − Δa_th ∓ Δa_bias (m/s²; g the side's
    :data:`~driverstyle.learn.observation.LANE_INCENTIVE_NAMES` inputs, the bias taken off a change
    to the left and added to one to the right, as asymmetric MOBIL's; with ``driver_idm`` g_own is
    the driver's own IDM's, as a MOBIL driver weighs its own gain) gives the side's logit
    log_odds + log σ(κ·m): about exp(log_odds) times as likely as keeping where the incentive is
    clear, ever less likely below the threshold. p, Δa_th and Δa_bias are a driver's: for a style
    policy the population's moved by c's :data:`~driverstyle.learn.config.LANE_STYLE_DIM` lane
    entries (each within :data:`MOBIL_PRIOR_BOUND`, tanh), so that c = 0 is the population; κ and
    log_odds are shared. It reads the incentive inputs in m/s² through the owning
    :class:`StyleBCNet`'s lane normalisation (:meth:`use_normalisation`), as :class:`IDMPrior` does."""

    def __init__(self, *, styled: bool, offset: int):
        super().__init__()
        init = MOBIL_PRIOR_INIT
        self.logit_politeness = nn.Parameter(torch.tensor(math.log(init["politeness"] / (1.0 - init["politeness"]))))
        self.log_threshold = nn.Parameter(torch.tensor(math.log(init["threshold"])))
        self.right_bias = nn.Parameter(torch.tensor(init["right_bias"]))
        self.log_sharpness = nn.Parameter(torch.tensor(math.log(init["sharpness"])))
        self.log_odds = nn.Parameter(torch.tensor(init["log_odds"]))
        self.per_driver = styled
        self.offset = offset  # c's first lane entry: after the IDM's log-ratios under the idm prior
        self._normalisation = None

    def use_normalisation(self, normalisation) -> None:
        """Read the head's input (mean, std) and log class weights from ``normalisation()`` at every call."""
        self._normalisation = normalisation

    def driver_params(self, c: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(politeness, threshold m/s², right bias m/s²): scalars for the population, (n,) for ``c``."""
        logit_p, log_th, bias = self.logit_politeness, self.log_threshold, self.right_bias
        if c is not None and self.per_driver:
            move = bounded(c[..., self.offset:self.offset + LANE_STYLE_DIM], MOBIL_PRIOR_BOUND)
            logit_p, log_th, bias = logit_p + move[..., 0], log_th + move[..., 1], bias + move[..., 2]
        return torch.sigmoid(logit_p), torch.exp(log_th), bias

    def forward(self, lane_x: torch.Tensor, c: torch.Tensor | None,
                driver_idm: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Logits (n, 3) of keep, left and right for the head's normalised inputs ``lane_x`` (the
        incentive inputs last), with the training's log class weights added (the head's logits'
        units). ``driver_idm``: (the current row's raw speed, gap, relative speed, has_leader
        (n, 4), :meth:`IDMPrior.current_row`; the driver's log IDM parameters (5,) or (n, 5),
        :meth:`IDMPrior.driver_log_params`), for the own gain by the driver's IDM; None: the
        rule's IDM (the incentive inputs' own)."""
        if self._normalisation is None:
            raise DriverstyleError("this mobil prior belongs to no StyleBCNet: it has no normalisation to work in")
        mean, std, log_weights = self._normalisation()
        k = len(LANE_INCENTIVE_NAMES)
        gain = lane_x[..., -k:] * std[-k:] + mean[-k:]  # left own, left follower, right own, right follower (m/s²)
        if driver_idm is not None:
            n = len(LANE_INPUT_COLUMNS)
            own = driver_own_gains(lane_x[..., :n] * std[:n] + mean[:n], *driver_idm)
            gain = torch.stack([own[0], gain[..., 1], own[1], gain[..., 3]], dim=-1)
        politeness, threshold, bias = self.driver_params(c)
        margin = torch.stack([gain[..., 0] + politeness * gain[..., 1] - threshold - bias,
                              gain[..., 2] + politeness * gain[..., 3] - threshold + bias], dim=-1)
        sides = self.log_odds + nn.functional.logsigmoid(self.log_sharpness.exp() * margin)
        # Calibrated log-odds, in the training's weighted units: lane_log_probs divides the weights out.
        return torch.cat([torch.zeros_like(sides[..., :1]), sides], dim=-1) + log_weights


#: m: a gap read back from the normalised inputs this close to GAP_RANGE is the head's "none"
#: (float32's round trip moves 200 m by about 1e-5 m; no real gap lies within it).
_NONE_TOLERANCE = 0.01


def driver_own_gains(lane_raw: torch.Tensor, row: torch.Tensor, log_params: torch.Tensor) -> list[torch.Tensor]:
    """MOBIL's own gain per side (left, right; m/s²) by a driver's IDM (``log_params``: log v0, T,
    s0, a, b, (5,) or (n, 5)), on the head's raw neighbour inputs ``lane_raw`` (n, 10) and the
    current row ``row`` (n, 4: speed, gap, relative speed, has_leader):
    :func:`~driverstyle.learn.observation.own_lane_gains` in torch."""
    _, tau, min_gap, accel, decel = log_params.exp().unbind(-1)
    speed, gap, relative, has_leader = row.unbind(-1)

    def none(g):
        return torch.where(g < GAP_RANGE - _NONE_TOLERANCE, g, torch.full_like(g, math.nan))

    return own_lane_gains(lane_raw, speed, torch.where(has_leader > 0.5, none(gap), torch.full_like(gap, math.nan)), speed + relative, none,
                          accel=accel, decel=decel, tau=tau, min_gap=min_gap)


def bounded(residual, bound):
    """``bound``·tanh(residual / bound): about ``residual`` when small, never beyond ±``bound``."""
    return bound * array_module(residual).tanh(residual / bound)


class _GaussianPolicy(nn.Module):
    """Shared layers θ then policy layers ω with a (mean, log_std) output; with the "idm"
    prior, the mean is the prior's plus ω's output bounded by ``residual_bound``."""

    def __init__(self, *, n_features: int, extra_inputs: int, config: TrainConfig, styled: bool = False, lane_inputs: int = 0):
        super().__init__()
        self.shared = mlp(n_features, config.shared_sizes, activate_last=True)
        self.policy = mlp(config.shared_sizes[-1] + extra_inputs, (*config.policy_sizes, 2), activate_last=False)
        self.log_std_range = (config.log_std_min, config.log_std_max)
        self.prior = IDMPrior(config=config, styled=styled) if config.prior == "idm" else None
        self.residual_bound = config.residual_bound  # m/s²
        # The lane-change head ω_lane: the shared features, the normalised neighbour features and
        # (a style policy, with either prior) the style vector c → logits of keep / left / right.
        self.lane: nn.Sequential | None = None
        self.lane_prior: MobilPrior | None = None
        self.lane_residual_bound = config.lane_residual_bound  # logits
        self.lane_own_gain = config.lane_own_gain
        if lane_inputs:
            width = config.shared_sizes[-1] + lane_inputs + (config.style_dim if styled else 0)
            self.lane = mlp(width, (*config.policy_sizes, len(LANE_CLASSES)), activate_last=False)
            if config.lane_prior == "mobil":
                # c's lane entries follow the IDM's log-ratios; a physics-informed c of the IDM's
                # alone (style_dim 5) leaves every driver the population's MOBIL parameters.
                offset = len(IDM_PRIOR_INIT) if config.prior == "idm" else 0
                per_driver = styled and config.style_dim != offset
                if per_driver and config.style_dim < offset + LANE_STYLE_DIM:
                    raise DriverstyleError(f"the mobil lane prior reads {LANE_STYLE_DIM} entries of the style vector after its first {offset}: "
                                           f"style_dim must be {offset} or at least {offset + LANE_STYLE_DIM}, got {config.style_dim}")
                self.lane_prior = MobilPrior(styled=per_driver, offset=offset)

    def omega(self) -> list[nn.Parameter]:
        """The policy layers' parameters ω (the prior's and the lane-change head's included): what
        the head's optimiser trains."""
        heads = [self.policy] + [m for m in (self.prior, self.lane, self.lane_prior) if m is not None]
        return [p for m in heads for p in m.parameters()]

    def lane_logits(self, features: torch.Tensor, lane_x: torch.Tensor, c: torch.Tensor | None = None, *,
                    obs: torch.Tensor) -> torch.Tensor:
        """Raw logits (n, 3) of the lane-change head on shared features, normalised neighbour
        features ``lane_x`` and the normalised observations ``obs`` the features came from (and c
        for a style policy); :meth:`StyleBCNet.lane_log_probs` turns them into calibrated
        log-probabilities."""
        if self.lane is None:
            raise DriverstyleError("this policy has no lane-change head; train on a table with lane changes")
        if c is not None and self.prior is not None:
            # The head reads the driver's IDM entries but does not move them: they stay the
            # car-following's (what identify compares and calibrate exports). It trains only the
            # entries after them (LANE_STYLE_DIM, its own).
            n = len(IDM_PRIOR_INIT)
            c = torch.cat([c[..., :n].detach(), c[..., n:]], dim=-1)
        inputs = [features, lane_x] + ([] if c is None else [c.expand(len(features), -1)])
        logits = self.lane(torch.cat(inputs, dim=-1))
        if self.lane_prior is None:
            return logits
        # MOBIL's criterion for left and right against keep, plus the MLP within ±lane_residual_bound.
        return bounded(logits, self.lane_residual_bound) + self.lane_prior_logits(lane_x, c, obs=obs)

    def lane_prior_logits(self, lane_x: torch.Tensor, c: torch.Tensor | None = None, *, obs: torch.Tensor) -> torch.Tensor:
        """The mobil prior's part of :meth:`lane_logits` (same arguments but the features)."""
        driver_idm = None
        if self.lane_own_gain == "driver":  # TrainConfig asks the idm prior for it
            # The driver's own IDM weighs its own gain. Detached: the head moves neither c's IDM
            # entries nor the population's IDM (they stay the car-following's).
            driver_idm = (self.prior.current_row(obs), self.prior.driver_log_params(None if c is None else c.detach()).detach())
        return self.lane_prior(lane_x, c, driver_idm)

    def head(self, features: torch.Tensor, obs: torch.Tensor | None = None, c: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.policy(features).unbind(-1)
        if self.prior is not None:
            mean = bounded(mean, self.residual_bound / self.prior.act_std) + self.prior(obs, c)
        return mean, log_std.clamp(*self.log_std_range)


class TargetPolicy(_GaussianPolicy):
    """π(a|s): θ_target → ω_target. Its input is the state only."""

    def __init__(self, *, n_features: int, config: TrainConfig, lane_inputs: int = 0):
        super().__init__(n_features=n_features, extra_inputs=0, config=config, lane_inputs=lane_inputs)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head(self.shared(obs), obs)


class StylePolicy(_GaussianPolicy):
    """π(a|s,c): θ_style → ω_style([shared features, c]); with the "idm" prior, c sets the
    driver's IDM parameters and ω_style (the residual) sees the shared features only."""

    def __init__(self, *, n_features: int, config: TrainConfig, lane_inputs: int = 0):
        super().__init__(n_features=n_features, extra_inputs=config.style_dim if config.prior == "none" else 0, config=config, styled=True,
                         lane_inputs=lane_inputs)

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

    def __init__(self, *, n_features: int, n_styles: int, config: TrainConfig, with_style: bool, lane_head: bool = False):
        super().__init__()
        # The mobil prior reads the incentive inputs: they are the head's whenever it is on.
        self.lane_incentive = config.lane_incentive or config.lane_prior == "mobil"
        lane_inputs = (len(LANE_INPUT_COLUMNS) + (len(LANE_INCENTIVE_NAMES) if self.lane_incentive else 0)) if lane_head else 0
        self.target = TargetPolicy(n_features=n_features, config=config, lane_inputs=lane_inputs)
        self.style: StylePolicy | None = None
        self.style_table: nn.Embedding | None = None
        if with_style:
            self.style = StylePolicy(n_features=n_features, config=config, lane_inputs=lane_inputs)
            self.style.shared.load_state_dict(self.target.shared.state_dict())
            self.style.shared.requires_grad_(False)
            self.style_table = nn.Embedding(n_styles, config.style_dim)
            nn.init.normal_(self.style_table.weight, std=config.style_init_std)
        self.register_buffer("obs_mean", torch.zeros(n_features))
        self.register_buffer("obs_std", torch.ones(n_features))
        self.register_buffer("act_mean", torch.zeros(()))
        self.register_buffer("act_std", torch.ones(()))
        if lane_head:
            # The lane-change head's input normalisation, and the log of its class weights
            # (keep, left, right), which training multiplies the likelihood by and inference
            # divides out again (lane_log_probs).
            self.register_buffer("lane_mean", torch.zeros(lane_inputs))
            self.register_buffer("lane_std", torch.ones(lane_inputs))
            self.register_buffer("lane_log_weights", torch.zeros(len(LANE_CLASSES)))
        for policy in (self.target, self.style):
            if policy is not None and policy.prior is not None:
                policy.prior.use_normalisation(self.normalisation)
            if policy is not None and policy.lane_prior is not None:
                policy.lane_prior.use_normalisation(self.lane_input_normalisation)

    @property
    def has_lane_head(self) -> bool:
        """Whether the policies have the lane-change head (a table with lane changes)."""
        return self.target.lane is not None

    def lane_normalisation(self) -> dict[str, torch.Tensor]:
        """The lane-change head's buffers (empty without the head), for the model file."""
        return {name: getattr(self, name) for name in ("lane_mean", "lane_std", "lane_log_weights")} if self.has_lane_head else {}

    def set_lane_normalisation(self, lane_raw: np.ndarray, obs_raw: np.ndarray, labels: np.ndarray, class_power: float) -> None:
        """Mean and standard deviation of the training rows' head inputs (:meth:`lane_x`), and the
        class weights w_k ∝ f_k^−``class_power`` (f_k the share of rows of class k, at least one
        row), scaled so that the mean weight over the rows is 1."""
        inputs = lane_head_inputs(lane_raw, obs_raw, incentive=self.lane_incentive)
        std = inputs.std(axis=0)
        self.lane_mean.copy_(torch.as_tensor(inputs.mean(axis=0)))
        self.lane_std.copy_(torch.as_tensor(np.where(std > 1e-6, std, 1.0)))
        share = np.maximum(np.bincount(labels, minlength=len(LANE_CLASSES)), 1) / max(len(labels), 1)
        weights = share ** -class_power
        weights /= float((share * weights).sum())
        self.lane_log_weights.copy_(torch.as_tensor(np.log(weights)))

    def lane_input_normalisation(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mean, std) of the head's inputs and its log class weights: what :class:`MobilPrior`
        reads its m/s² back through and expresses its logits in (a bound method, so that a copy
        of the net reads the copy's buffers)."""
        return self.lane_mean, self.lane_std, self.lane_log_weights

    def lane_x(self, lane_raw: np.ndarray, obs_raw: np.ndarray, device=None) -> torch.Tensor:
        """The head's normalised inputs from raw neighbour inputs ``lane_raw``
        (:func:`~driverstyle.learn.observation.lane_features_from_arrays`) and raw observations
        ``obs_raw`` (numpy): :func:`~driverstyle.learn.observation.lane_head_inputs` by the
        config's ``lane_incentive``."""
        inputs = torch.as_tensor(lane_head_inputs(lane_raw, obs_raw, incentive=self.lane_incentive), device=device)
        return (inputs - self.lane_mean) / self.lane_std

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


def lane_mask(lane_raw: torch.Tensor, labels: torch.Tensor | None = None, sides: torch.Tensor | None = None) -> torch.Tensor:
    """The classes open to each row, bool (n, 3): keep always, left/right where that lane exists
    (raw lane features, LANE_INPUT_COLUMNS' last two) and, with ``sides`` (bool (n, 2), left then
    right: :func:`~driverstyle.learn.observation.open_lane_sides`), where the head's rules leave
    that side open; the recorded class in any case."""
    open_ = torch.stack([torch.ones_like(lane_raw[:, -2], dtype=torch.bool), lane_raw[:, -2] > 0.5, lane_raw[:, -1] > 0.5], dim=-1)
    if sides is not None:
        open_[:, 1:] &= sides.to(torch.bool)
    if labels is not None:
        open_ = open_ | nn.functional.one_hot(labels, len(LANE_CLASSES)).bool()
    return open_


def labels_under_rule(labels: np.ndarray, sides: np.ndarray | None) -> np.ndarray:
    """``labels`` (indices into LANE_CLASSES) with every recorded change to a side that ``sides``
    (bool (n, 2), left then right: the head's rules) closes read as keep: no controller under the
    rules can make it, and a head that learned it would offer changes near it that they then drop."""
    if sides is None:
        return labels
    refused = ((labels == 1) & ~sides[:, 0]) | ((labels == 2) & ~sides[:, 1])
    return np.where(refused, 0, labels)


def lane_log_probs(logits: torch.Tensor, mask: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
    """Calibrated log-probabilities (n, 3) of keep / left / right: the head's logits with the
    training's class weights divided out (a likelihood weighted by w_k is maximised by q_k ∝ w_k·p_k)
    and closed classes at −inf."""
    return torch.log_softmax((logits - log_weights).masked_fill(~mask, -torch.inf), dim=-1)


def lane_loss(logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
    """Per-row training loss of the lane-change head: the categorical NLL of the recorded class
    among the open ones, weighted by its class weight (nats)."""
    log_p = torch.log_softmax(logits.masked_fill(~mask, -torch.inf), dim=-1).gather(1, labels[:, None])[:, 0]
    return -log_weights.exp()[labels] * log_p


@dataclass(frozen=True, kw_only=True, eq=False)
class LaneRows:
    """The lane-change head's rows as tensors: normalised features (n, 10), classes (n,), open
    classes (n, 3) and the net's log class weights (3,)."""

    x: torch.Tensor
    labels: torch.Tensor
    mask: torch.Tensor
    log_weights: torch.Tensor

    def take(self, idx: torch.Tensor) -> "LaneRows":
        return LaneRows(x=self.x[idx], labels=self.labels[idx], mask=self.mask[idx], log_weights=self.log_weights)

    @classmethod
    def of(cls, net: "StyleBCNet", lane_raw: np.ndarray, obs_raw: np.ndarray, labels: np.ndarray, sides: np.ndarray | None,
           device=None) -> "LaneRows":
        """The rows of raw neighbour inputs ``lane_raw`` and observations ``obs_raw`` (numpy; the
        head's inputs: :meth:`StyleBCNet.lane_x`) and recorded ``labels`` under the head's rules
        ``sides`` (:func:`~driverstyle.learn.observation.open_lane_sides`): a recorded change they
        close reads as keep (:func:`labels_under_rule`), and the closed sides are masked."""
        raw = torch.as_tensor(lane_raw, device=device)
        labels = torch.as_tensor(labels_under_rule(labels, sides), device=device)
        mask = lane_mask(raw, labels, None if sides is None else torch.as_tensor(sides, device=device))
        return cls(x=net.lane_x(lane_raw, obs_raw, device), labels=labels, mask=mask, log_weights=net.lane_log_weights)


def style_errors(style: StylePolicy, vectors: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, codes: torch.Tensor, n_episodes: int, *, metric: str = "nll",
                 lane: LaneRows | None = None) -> torch.Tensor:
    """Mean error of every episode under every style vector, shape (E, len(vectors)) (Eq. 6's criterion).

    ``obs`` and ``act`` are normalised; ``codes`` gives each row's episode. ``metric`` "nll" is
    the Gaussian negative log-likelihood (nats per row), "mse" the squared error of the mean.
    With ``lane`` (the same rows' lane-change data) "nll" is the joint likelihood's: the accel's
    plus the lane-change head's calibrated categorical NLL of the recorded class.
    """
    if metric not in ("nll", "mse"):
        raise DriverstyleError(f"unknown error metric {metric!r}; choose nll or mse")
    totals = torch.zeros(len(vectors), n_episodes, device=vectors.device)
    with torch.no_grad():
        features = style.shared(obs)
        for row, c in enumerate(vectors):  # one pass over the data per style vector
            mean, log_std = style.styled(features, c.expand(len(features), -1), obs)
            error = gaussian_nll(mean, log_std, act) if metric == "nll" else (mean - act) ** 2
            if lane is not None and metric == "nll":
                log_p = lane_log_probs(style.lane_logits(features, lane.x, c, obs=obs), lane.mask, lane.log_weights)
                error = error - log_p.gather(1, lane.labels[:, None])[:, 0]
            totals[row].index_add_(0, codes, error)
    counts = torch.bincount(codes, minlength=n_episodes)
    return (totals / counts).T  # NaN for an episode without rows
