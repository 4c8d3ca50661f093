"""GAIL (Ho & Ermon 2016) and InfoGAIL (Li, Song & Ermon 2017), the paper's baselines.

Both learn in an environment the caller builds and passes in (as ``imitation``'s algorithms take a
``venv``): the CLI and the benchmarks give :class:`driverstyle.envs.CarFollowingEnv` (SUMO through
libsumo). ``learn/`` never imports a simulator; :class:`DrivingEnv` is all it needs of one. The
policy optimiser is :mod:`~driverstyle.learn.ppo`, starting from a BC policy as InfoGAIL does:

1. BC on the demonstrations (:func:`driverstyle.learn.train.train`, ``algo="bc"``);
2. each iteration, roll whole episodes out with the current policy (InfoGAIL: a latent code c
   drawn uniformly per episode, fed to the policy as a one-hot vector);
3. reward r = −log(1 − D(s, a)) (GAIL's cost log D_policy, as a reward), plus for InfoGAIL the
   mutual-information bonus λ_I·(log Q(c | s, a) + log |C|) (the variational lower bound; the
   constant log |C| makes an uninformative posterior cost nothing, so the bonus does not, on
   average, reward ending an episode early), from D and Q as they stand;
4. the discriminator D(s, a) learns demonstrations (label 1) from the rollout (label 0);
   InfoGAIL's posterior Q(c | s, a) learns the rollout's codes from its states and actions;
5. a PPO update of the policy on the rewards of step 3.

The result is an ordinary driverstyle model: ``gail`` has one policy (like ``bc``); ``infogail``
keeps the style table as the identity, so row i of C is code i, and each demonstrated driver is
given the code that the posterior infers from its demonstrations (the majority over its
episodes), which is what ``drive --driver`` uses.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import pandas as pd
import torch
from torch import nn
from torch.nn import functional as F
from tqdm.auto import tqdm

from driverstyle.learn.model import ADVERSARIAL_ALGOS, StyleBCModel, StyleBCNet, TrainConfig, mlp
from driverstyle.learn.ppo import PPO, Critic, PPOConfig, Rollout, gaussian_log_prob
from driverstyle.learn.train import TrainingData, _seeded, _time_step, train
from driverstyle.types import DriverstyleError
from driverstyle.table import validate_table


class DrivingEnv(Protocol):
    """What the adversarial trainer needs of its environment: a gymnasium environment whose
    observation is the policy's features of the current row (:mod:`driverstyle.learn.observation`,
    speed first, m/s), whose action is a normalised acceleration, and whose episode ends with
    ``terminated`` on a collision and ``truncated`` at its duration; ``scenario`` and
    ``to_action`` are read from ``env.unwrapped`` (so a ``gymnasium.make`` wrapper is fine).
    :class:`driverstyle.envs.CarFollowingEnv` is one."""

    scenario: Any  # has ``name`` and ``step_length`` (s)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]: ...

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]: ...

    def to_action(self, accel: float) -> np.ndarray:
        """The normalised action of an acceleration (m/s²)."""


@dataclass(frozen=True, kw_only=True)
class AdversarialConfig:
    """GAIL and InfoGAIL settings; the networks' sizes and the BC start come from a TrainConfig."""

    env_steps: int = 100_000  # simulator steps (0.1 s each) of rollouts in all; whole episodes, so up to one more
    rollout_steps: int = 2_000  # steps per iteration (whole episodes: 10 of the environment's default 20 s)
    n_codes: int = 3  # InfoGAIL: |C|, values of the latent code
    info_weight: float = 2.0  # InfoGAIL: λ_I, weight of the mutual-information bonus
    # InfoGAIL: std of the initial weights from the one-hot code into the policy's first head layer
    # (None: torch's default, ±1/√fan_in). Codes must start out driving visibly apart for Q to
    # find them; measured on the built-in styles (150 000 steps): torch's default left Q at
    # chance and the three codes within 0.2 m/s of each other; 1.0 gave Q 95 % and three codes
    # 21–28 m/s apart.
    code_init_std: float | None = 1.0
    disc_sizes: tuple[int, ...] = (64, 64)  # hidden widths of D and Q (tanh)
    # Adam, D and Q. Per-step (state, accel) pairs of a BC policy and of the demonstrations overlap
    # widely; at 3e-4 and one pass per rollout D stayed at chance (0.5) for 100 000 steps.
    disc_lr: float = 1e-3
    disc_epochs: int = 3  # passes of D and Q over each rollout
    critic_warmup: int = 1  # first iterations that fit the critic only (the actor is BC-trained, the critic is not)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    seed: int = 0  # seeds the environment's traffic, the codes and the action noise

    def __post_init__(self) -> None:
        whole = lambda k, low: isinstance(getattr(self, k), int) and not isinstance(getattr(self, k), bool) and getattr(self, k) >= low  # noqa: E731
        bad = [f"{k}={getattr(self, k)!r}" for k in ("env_steps", "rollout_steps", "disc_epochs") if not whole(k, 1)]
        bad += [f"{k}={getattr(self, k)!r}" for k in ("critic_warmup", "seed") if not whole(k, 0)]
        if not whole("n_codes", 2):
            bad.append(f"n_codes={self.n_codes!r} (InfoGAIL needs at least 2 codes)")
        if not self.disc_sizes or not all(isinstance(w, int) and w > 0 for w in self.disc_sizes):
            bad.append(f"disc_sizes={self.disc_sizes!r}")
        if not (isinstance(self.ppo.minibatch, int) and self.ppo.minibatch > 1 and self.ppo.epochs >= 1):
            bad.append(f"ppo.minibatch={self.ppo.minibatch!r} ppo.epochs={self.ppo.epochs!r}")
        if not bad and self.env_steps <= self.critic_warmup * self.rollout_steps:
            bad.append(f"env_steps={self.env_steps} leaves no PPO update after the critic's warm-up of {self.critic_warmup} × {self.rollout_steps} steps; "
                       f"give more than {self.critic_warmup * self.rollout_steps}")
        if not (self.info_weight >= 0 and self.disc_lr > 0) or (self.code_init_std is not None and not self.code_init_std > 0):
            bad.append(f"info_weight={self.info_weight!r} disc_lr={self.disc_lr!r} code_init_std={self.code_init_std!r}")
        if bad:
            raise DriverstyleError(f"invalid GAIL/InfoGAIL configuration: {'; '.join(bad)}")


@dataclass(frozen=True, kw_only=True, eq=False)
class AdversarialResult:
    model: StyleBCModel
    env_steps: int  # simulator steps rolled out
    seconds: float  # wall time, BC start included
    log: pd.DataFrame  # one row per iteration: env_steps, disc_expert, disc_policy, posterior_acc, collisions, …


class _Actor(nn.Module):
    """The policy PPO trains, on ``[normalised obs, one-hot code]`` (no code for GAIL)."""

    def __init__(self, net: StyleBCNet, n_features: int):
        super().__init__()
        self.net, self.n_features = net, n_features

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.net.style is None:
            return self.net.target(inputs)
        return self.net.style(inputs[:, : self.n_features], inputs[:, self.n_features :])


def _infogail_net(bc: StyleBCNet, *, n_features: int, n_codes: int, config: TrainConfig, code_init_std: float | None) -> StyleBCNet:
    """A styled net with BC's layers and random weights (std ``code_init_std``) on the code inputs.

    They are not zeroed: a policy that ignores its code is a saddle of the mutual-information
    bonus (Q learns nothing from it, so nothing rewards using the code); codes that drive apart
    from the start give Q something to find and the bonus something to keep, while D pulls each
    code's driving towards the demonstrations."""
    net = StyleBCNet(n_features=n_features, n_styles=n_codes, config=config, with_style=True)
    net.load_state_dict(bc.state_dict(), strict=False)  # the target policy and the normalisation
    net.style.shared.load_state_dict(bc.target.shared.state_dict())
    with torch.no_grad():
        for mine, theirs in zip(net.style.policy, bc.target.policy):
            if isinstance(mine, nn.Linear):
                if code_init_std is not None and mine.in_features > theirs.in_features:
                    mine.weight[:, theirs.in_features :].normal_(0.0, code_init_std)
                mine.weight[:, : theirs.in_features] = theirs.weight
                mine.bias.copy_(theirs.bias)
        net.style_table.weight.copy_(torch.eye(n_codes))
    net.style_table.requires_grad_(False)  # row i of C is code i for good
    net.style.shared.requires_grad_(True)  # InfoGAIL trains the whole policy
    return net


def train_adversarial(
    table: pd.DataFrame,
    *,
    algo: str,
    env: DrivingEnv,
    config: TrainConfig | None = None,
    adversarial: AdversarialConfig | None = None,
    progress: bool = True,
) -> AdversarialResult:
    """GAIL or InfoGAIL from a validated trajectory table whose time step is the environment's.

    ``env`` (a :class:`DrivingEnv`, e.g. ``driverstyle.envs.CarFollowingEnv(scenario=...)``) is
    where the rollouts drive; its episodes (scenario, duration) are the caller's choice, and the
    caller closes it. The first rollout resets it with ``adversarial.seed``."""
    table = validate_table(table, "the table given to train_adversarial()")  # the CLI's checks, for Python callers too
    if algo not in ADVERSARIAL_ALGOS:
        raise DriverstyleError(f"unknown adversarial algorithm {algo!r}; choose one of: {', '.join(ADVERSARIAL_ALGOS)}")
    config = config if config is not None else TrainConfig()
    adv = adversarial if adversarial is not None else AdversarialConfig()
    if config.history:
        raise DriverstyleError(f"{algo} learns from the environment's observation, the current row only: use history 0 (got {config.history})")
    if config.prior != "none":
        raise DriverstyleError(f"{algo} trains the paper's policy network: use prior 'none' (got {config.prior!r})")
    started = time.perf_counter()
    scenario = env.unwrapped.scenario
    dt = _time_step(table)
    if abs(dt - scenario.step_length) > 1e-9:
        raise DriverstyleError(f"the table steps {dt} s but scenario {scenario.name} steps {scenario.step_length} s; {algo} learns in that scenario")
    bc = train(table, algo="bc", config=config, progress=progress)
    n_codes = adv.n_codes if algo == "infogail" else 0
    with _seeded(adv.seed):
        learner = _Learner(bc=bc, table=table, algo=algo, config=config, adv=adv, n_codes=n_codes, env=env)
        log = learner.run(progress=progress)
        model = learner.model(bc)
    return AdversarialResult(model=model, env_steps=int(log["env_steps"].iloc[-1]), seconds=time.perf_counter() - started, log=log)


class _Learner:
    """The GAIL/InfoGAIL loop of one run: nets, optimisers, the environment, and the expert rows."""

    def __init__(self, *, bc: StyleBCModel, table: pd.DataFrame, algo: str, config: TrainConfig, adv: AdversarialConfig, n_codes: int, env: DrivingEnv):
        self.algo, self.adv, self.n_codes, self.env = algo, adv, n_codes, env
        self.to_action = env.unwrapped.to_action
        self.dt = env.unwrapped.scenario.step_length  # s
        self.n_features = bc.n_features
        if n_codes:
            self.config = replace(config, style_dim=n_codes)
            self.net = _infogail_net(bc.net, n_features=self.n_features, n_codes=n_codes, config=self.config, code_init_std=adv.code_init_std)
        else:
            self.config = config
            self.net = bc.net
        self.net.train()
        self.actor = _Actor(self.net, self.n_features)
        self.generator = torch.Generator().manual_seed(adv.seed)
        self.critic = Critic(self.n_features + n_codes)
        self.ppo = PPO(actor=self.actor, critic=self.critic, config=adv.ppo, generator=self.generator)
        # D and Q see the normalised observation and the normalised acceleration executed.
        self.disc = mlp(self.n_features + 1, (*adv.disc_sizes, 1), activate_last=False)
        self.posterior = mlp(self.n_features + 1, (*adv.disc_sizes, n_codes), activate_last=False) if n_codes else None
        heads = [*self.disc.parameters(), *([] if self.posterior is None else self.posterior.parameters())]
        self.disc_opt = torch.optim.Adam(heads, lr=adv.disc_lr)
        data = TrainingData.from_table(table, history=0)
        self.data = data
        self.expert = self._disc_inputs(torch.as_tensor(data.obs), torch.as_tensor(data.act))
        # A fixed random sample of the demonstrations (every driver) to report D's view of them.
        self.expert_probe = self.expert[torch.randperm(len(self.expert), generator=self.generator)[:4096]]
        self.reward_scale: float | None = None  # running std of the discounted return

    def _disc_inputs(self, obs_raw: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
        net = self.net
        return torch.cat([net.normalise_obs(obs_raw), ((accel - net.act_mean) / net.act_std)[:, None]], dim=1)

    def _inputs(self, obs_raw: np.ndarray, code: int) -> torch.Tensor:
        x = self.net.normalise_obs(torch.as_tensor(obs_raw, dtype=torch.float32)[None])
        if self.n_codes:
            x = torch.cat([x, F.one_hot(torch.tensor([code]), self.n_codes).float()], dim=1)
        return x

    @torch.no_grad()
    def collect(self, min_steps: int, first_seed: int | None) -> tuple[Rollout, dict]:
        """Whole episodes of the current policy, at least ``min_steps`` steps."""
        env, net, dt = self.env, self.net, self.dt
        steps: list[tuple] = []  # (inputs, u, log_prob, raw obs, executed accel m/s², code) per step
        ends: list[bool] = []
        final_values: dict[int, torch.Tensor] = {}  # step index → V of the obs after it, where an episode was cut short by time
        collisions = episodes = 0
        while len(steps) < min_steps:
            obs, _ = env.reset(seed=first_seed if episodes == 0 else None)
            code = int(torch.randint(self.n_codes, (1,), generator=self.generator)) if self.n_codes else 0
            x = self._inputs(obs, code)
            done = False
            while not done:
                mean, log_std = self.actor(x)
                u = mean + log_std.exp() * torch.randn(mean.shape, generator=self.generator)
                accel = float(u * net.act_std + net.act_mean)
                next_obs, _, terminated, truncated, info = env.step(self.to_action(accel))
                # The table's accel is the executed one, (v' − v)/dt: not the command, which SUMO
                # clips (and which a vehicle at rest cannot carry out by braking).
                executed = (float(next_obs[0]) - float(obs[0])) / dt
                steps.append((x[0], u[0], gaussian_log_prob(mean, log_std, u)[0], obs, executed, code))
                done = terminated or truncated
                ends.append(done)
                obs, x = next_obs, self._inputs(next_obs, code)
            if not terminated:  # truncated: bootstrap from the last observation; a collision is terminal (0)
                final_values[len(steps) - 1] = self.critic(x)[0]
            collisions += int(terminated)
            episodes += 1
        inputs, actions, log_probs, obs_raw, executed, codes = zip(*steps)
        inputs = torch.stack(inputs)
        values = self.critic(inputs)
        next_values = torch.cat([values[1:], torch.zeros(1)])
        end = torch.tensor(ends)
        next_values[end] = 0.0
        for i, v in final_values.items():
            next_values[i] = v
        rollout = Rollout(inputs=inputs, actions=torch.stack(actions), log_probs=torch.stack(log_probs),
                          values=values, next_values=next_values, episode_end=end)
        extra = {"obs_raw": torch.as_tensor(np.array(obs_raw)), "accel": torch.tensor(executed, dtype=torch.float32),
                 "codes": torch.tensor(codes), "episodes": episodes, "collisions": collisions}
        return rollout, extra

    def update_discriminator(self, policy_in: torch.Tensor, codes: torch.Tensor) -> None:
        """D: demonstrations 1, rollout 0, on equal minibatches; Q: the rollout's codes."""
        mb = self.adv.ppo.minibatch
        for _ in range(self.adv.disc_epochs):
            for idx in torch.randperm(len(policy_in), generator=self.generator).split(mb):
                expert = self.expert[torch.randint(len(self.expert), (len(idx),), generator=self.generator)]
                logits = self.disc(torch.cat([expert, policy_in[idx]])).squeeze(-1)
                labels = torch.cat([torch.ones(len(idx)), torch.zeros(len(idx))])
                loss = F.binary_cross_entropy_with_logits(logits, labels)
                if self.posterior is not None:
                    loss = loss + F.cross_entropy(self.posterior(policy_in[idx]), codes[idx])
                self.disc_opt.zero_grad()
                loss.backward()
                self.disc_opt.step()

    @torch.no_grad()
    def rewards(self, policy_in: torch.Tensor, codes: torch.Tensor) -> tuple[torch.Tensor, dict]:
        logits = self.disc(policy_in).squeeze(-1)
        reward = F.softplus(logits)  # −log(1 − D), D = sigmoid(logit)
        stats = {"disc_policy": float(torch.sigmoid(logits).mean()), "disc_expert": float(torch.sigmoid(self.disc(self.expert_probe).squeeze(-1)).mean())}
        if self.posterior is not None:
            log_q = F.log_softmax(self.posterior(policy_in), dim=1)
            reward = reward + self.adv.info_weight * (log_q.gather(1, codes[:, None]).squeeze(1) + math.log(self.n_codes))
            stats["posterior_acc"] = float((log_q.argmax(dim=1) == codes).float().mean())
        return reward, stats

    def scaled(self, reward: torch.Tensor, episode_end: torch.Tensor) -> torch.Tensor:
        """Rewards divided by a running standard deviation of their discounted return (as
        gymnasium's NormalizeReward), so the critic's targets stay near unit scale whatever D's
        confidence."""
        gamma, running, returns = self.adv.ppo.gamma, 0.0, np.empty(len(reward))
        for t, (r, end) in enumerate(zip(reward.tolist(), episode_end.tolist())):
            running = r + gamma * running
            returns[t] = running
            if end:
                running = 0.0
        std = float(returns.std()) + 1e-8
        self.reward_scale = std if self.reward_scale is None else 0.9 * self.reward_scale + 0.1 * std
        return reward / self.reward_scale

    def run(self, *, progress: bool) -> pd.DataFrame:
        adv, log, steps, iteration = self.adv, [], 0, 0
        with tqdm(total=adv.env_steps, desc=f"train {self.algo}", unit="step", disable=not progress) as bar:
            while steps < adv.env_steps:
                rollout, extra = self.collect(min(adv.rollout_steps, adv.env_steps - steps), adv.seed if iteration == 0 else None)
                steps += len(rollout.actions)
                policy_in = self._disc_inputs(extra["obs_raw"], extra["accel"])
                # Rewards from D and Q as they stand, before they see this rollout: a posterior
                # fitted to the rollout's own episodes would reward what it memorised of them.
                reward, stats = self.rewards(policy_in, extra["codes"])
                self.update_discriminator(policy_in, extra["codes"])
                stats["reward"] = float(reward.mean())
                stats.update(self.ppo.update(rollout, self.scaled(reward, rollout.episode_end), train_actor=iteration >= adv.critic_warmup))
                speed = extra["obs_raw"][:, 0]
                log.append({"iteration": iteration, "env_steps": steps, "episodes": extra["episodes"], "collisions": extra["collisions"],
                            "avg_speed": float(speed.mean()), **stats})
                bar.update(len(rollout.actions))
                bar.set_postfix({k: f"{stats[k]:.2f}" for k in ("disc_expert", "disc_policy", "posterior_acc") if k in stats})
                iteration += 1
        return pd.DataFrame(log)

    @torch.no_grad()
    def model(self, bc: StyleBCModel) -> StyleBCModel:
        net = self.net.eval()
        net.requires_grad_(False)
        if not self.n_codes:
            return replace(bc, algo="gail", net=net)
        # Each demonstrated episode takes the code the posterior infers from its rows (mean log Q),
        # each driver the code most of its episodes took.
        data = self.data
        log_q = F.log_softmax(self.posterior(self.expert), dim=1)
        n_episodes = len(data.episode_keys)
        totals = torch.zeros(n_episodes, self.n_codes).index_add_(0, torch.as_tensor(data.episode_codes), log_q)
        episode_rows = totals.argmax(dim=1).numpy()
        votes = np.zeros((len(data.driver_ids), self.n_codes), dtype=np.int64)
        np.add.at(votes, (data.episode_driver, episode_rows), 1)
        keys = data.episode_keys
        return replace(
            bc, algo="infogail", config=self.config, net=net, driver_rows=votes.argmax(axis=1).astype(np.int64),
            episode_rows={(d, e): int(r) for d, e, r in zip(keys["driver_id"], keys["episode_id"], episode_rows)},
        )
