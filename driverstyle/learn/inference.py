"""Inference for simulator controllers: :class:`MeanPolicy`, a model's mean action at a few
dozen rows per call without torch's module machinery."""

from __future__ import annotations

from contextlib import contextmanager
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from driverstyle.learn.networks import bounded, idm_prior_accel

if TYPE_CHECKING:
    from driverstyle.learn.model import StyleBCModel


@contextmanager
def one_thread():
    """torch on one thread within the block (the count before is restored after): a forward over
    a step's vehicles is far faster so, as several threads spin-wait for each other on every
    matmul (measured 100x slower at 30 rows on a busy 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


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

    The hidden layers run in sigmoid form (:meth:`_sigmoid_form`): tanh(z) = 2σ(2z) − 1, with
    the 2 and the −1 folded into the weights once, because torch's tanh is scalar code on CPU
    while its sigmoid is vectorised (measured on 1,000 × 128 floats: 0.64 against 0.13 ms; the
    tanh calls were half the forward). The outputs agree with tanh's to ~1e-6.
    """

    def __init__(self, model: StyleBCModel, driver_index: np.ndarray | int | None = None) -> None:
        net = model.net
        plain = lambda t: t.detach().to("cpu", torch.float32).clone()  # noqa: E731
        linears = lambda *seqs: [(plain(m.weight).T.contiguous(), plain(m.bias)) for seq in seqs for m in seq if isinstance(m, nn.Linear)]  # noqa: E731
        self.model = model
        self.driver_index = driver_index
        self.target, _ = self._sigmoid_form(self._mean_only(linears(net.target.shared, net.target.policy)))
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
            self.style, self.style_bias = self._sigmoid_form(self._mean_only(layers), self.head,
                                                             torch.from_numpy(bias[:, :1] if self.head == len(layers) - 1 else bias))
            self.style_bias = np.ascontiguousarray(self.style_bias.numpy())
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
    def _sigmoid_form(layers: list, at: int = -1, row_bias: torch.Tensor | None = None) -> tuple[list, torch.Tensor | None]:
        """``layers`` (linear, with tanh between) rewritten for sigmoids between, the same
        function: with h = tanh(z) = 2s − 1, s = σ(2z), a layer after a hidden one takes s with
        weights 2W and bias b − ΣW (its inputs' column sums), and a hidden layer's weights and
        bias are doubled, so that its output is 2z. ``row_bias`` (rows of biases for layer
        ``at``) is rewritten as that layer's bias is."""
        last = len(layers) - 1
        out = []
        for i, (w, b) in enumerate(layers):
            shift = w.sum(dim=0) if i > 0 else 0.0  # −1 of every input h, through W
            w, b = (2.0 * w if i > 0 else w), b - shift
            if i == at and row_bias is not None:
                row_bias = row_bias - shift
            if i < last:
                w, b = 2.0 * w, 2.0 * b
                if i == at and row_bias is not None:
                    row_bias = 2.0 * row_bias
            out.append((w.contiguous(), b.contiguous()))
        return out, row_bias

    @staticmethod
    def _run(layers: list, x: torch.Tensor, row_bias: torch.Tensor | None = None, at: int = -1) -> torch.Tensor:
        """The mean output of linear layers in :meth:`_sigmoid_form` (sigmoids between); layer
        ``at`` takes ``row_bias``."""
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            x = torch.addmm(row_bias if i == at else b, x, w)
            if i < last:
                x.sigmoid_()
        return x[:, 0]

    def __call__(self, features: np.ndarray, driver_index: np.ndarray | int | None = None) -> np.ndarray:
        """Accelerations (m/s², float64) for ``features``; ``driver_index`` per row (or one for
        all; None: the one given at construction), as in :meth:`StyleBCModel.act`."""
        obs = self.model.observations(features)
        index = self.driver_index if driver_index is None else driver_index
        with one_thread(), torch.inference_mode():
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
        return self.model.cap(obs, accel)
