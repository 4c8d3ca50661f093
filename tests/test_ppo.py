"""PPO (driverstyle.learn.ppo) improves a simple continuous-action objective: one-step episodes
whose reward is −(a − 2x)², x ~ U(−1, 1); the best policy is a = 2x."""

import torch
from torch import nn

from driverstyle.learn.ppo import PPO, Critic, PPOConfig, Rollout, gaussian_log_prob

STEPS = 400  # per rollout
UPDATES = 25


class LinearGaussian(nn.Module):
    """x → (mean = w·x + c, log σ): the actor PPO updates."""

    def __init__(self):
        super().__init__()
        self.mean = nn.Linear(1, 1)
        self.log_std = nn.Parameter(torch.tensor(-0.5))
        nn.init.zeros_(self.mean.weight)
        nn.init.zeros_(self.mean.bias)

    def forward(self, x):
        return self.mean(x).squeeze(-1), self.log_std.expand(len(x))


def reward(x, a):
    return -((a - 2.0 * x[:, 0]) ** 2)


def train(*, train_actor: bool, seed: int = 0) -> tuple[float, float]:
    """Expected reward of the mean action on fresh states before and after PPO."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    actor, critic = LinearGaussian(), Critic(1, sizes=(16,))
    ppo = PPO(actor=actor, critic=critic, config=PPOConfig(actor_lr=3e-2, critic_lr=1e-2, minibatch=100, target_kl=0.1),
              generator=generator)
    test_x = torch.rand(1000, 1, generator=generator) * 2 - 1

    def score() -> float:
        with torch.no_grad():
            return float(reward(test_x, actor(test_x)[0]).mean())

    before = score()
    for _ in range(UPDATES):
        x = torch.rand(STEPS, 1, generator=generator) * 2 - 1
        with torch.no_grad():
            mean, log_std = actor(x)
            a = mean + torch.exp(log_std) * torch.randn(STEPS, generator=generator)
            rollout = Rollout(inputs=x, actions=a, log_probs=gaussian_log_prob(mean, log_std, a), values=critic(x),
                              next_values=torch.zeros(STEPS), episode_end=torch.ones(STEPS, dtype=torch.bool))
        ppo.update(rollout, reward(x, a), train_actor=train_actor)
    return before, score()


def test_ppo_improves_a_simple_objective():
    before, after = train(train_actor=True)
    # The zero policy scores −E[4x²] = −4/3; PPO brings the mean action close to 2x.
    assert abs(before + 4 / 3) < 0.1
    assert after > -0.05, (before, after)


def test_without_actor_updates_nothing_improves():
    before, after = train(train_actor=False)
    assert after == before
