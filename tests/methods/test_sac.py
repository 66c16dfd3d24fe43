"""The SAC math of methods/sac.py: squashed-Gaussian log-probs, the TD target, one update step
and the frozen critic path, each checked against numbers computed independently."""

import copy
import math

import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform
from torch.nn import functional as F

from methods.sac import EnsembleMLP, SACAgent, SACConfig, SquashedGaussianActor


def _heads(actor, x):
    """(mean, log_std) from the actor's own layers; the log-std squash is the documented one:
    log_std_min + (log_std_max - log_std_min) * (tanh(raw) + 1) / 2."""
    h = actor.trunk(x)
    lo, hi = actor.log_std_min, actor.log_std_max
    return actor.mean(h), lo + (hi - lo) * (torch.tanh(actor.log_std(h)) + 1) / 2


def _spread_actor(in_dim, out_dim, mean_offset, seed, log_std_range=(-5.0, 2.0)):
    """An actor whose heads are not the near-zero init, with means pushed to +-mean_offset."""
    torch.manual_seed(seed)
    actor = SquashedGaussianActor(in_dim, out_dim, (16,), log_std_range)
    with torch.no_grad():
        actor.mean.weight.normal_(0, 1)
        actor.log_std.weight.normal_(0, 0.5)
        signs = torch.tensor([(-1) ** i for i in range(out_dim)], dtype=torch.float32)
        actor.mean.bias.copy_(signs * mean_offset)
    return actor


# ---- SquashedGaussianActor ----------------------------------------------------------------------

@pytest.mark.parametrize("mean_offset", [0.0, 2.0, 8.0, 20.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_log_prob_matches_torch_tanh_normal(mean_offset, seed):
    actor = _spread_actor(4, 3, mean_offset, seed)
    x = torch.randn(64, 4, generator=torch.Generator().manual_seed(100 + seed))
    action, log_prob = actor(x, torch.Generator().manual_seed(seed))
    with torch.no_grad():
        mean, log_std = _heads(actor, x)
        noise = torch.randn(mean.shape, generator=torch.Generator().manual_seed(seed))
        u = mean + log_std.exp() * noise
    assert log_prob.shape == (64,)
    assert torch.allclose(action, torch.tanh(u), atol=1e-6), "the same noise was drawn"

    dist = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform(cache_size=1)])
    y = dist.transforms[0](u)  # cached, so log_prob inverts to u exactly even where tanh(u) == +-1
    reference = dist.log_prob(y).sum(-1)
    assert torch.isfinite(log_prob).all()
    assert torch.allclose(log_prob.detach(), reference, rtol=1e-5, atol=1e-4)

    # and against float64 with the Jacobian written as -2 log cosh(u), stable for any |u| here
    u64, mean64, log_std64 = u.double(), mean.double(), log_std.double()
    exact = (Normal(mean64, log_std64.exp()).log_prob(u64) + 2 * torch.log(torch.cosh(u64))).sum(-1)
    assert torch.allclose(log_prob.double(), exact, rtol=1e-5, atol=1e-3)

    if mean_offset >= 8:  # where |u| is large the textbook log(1 - tanh(u)^2) is unusable
        naive = (Normal(mean, log_std.exp()).log_prob(u) - torch.log(1 - torch.tanh(u) ** 2)).sum(-1)
        assert not torch.allclose(naive, exact.float(), rtol=1e-3, atol=1e-2)


def test_log_prob_has_gradients_through_mean_and_log_std():
    actor = _spread_actor(4, 2, 1.0, 0)
    _, log_prob = actor(torch.randn(8, 4), torch.Generator().manual_seed(0))
    log_prob.sum().backward()
    assert actor.mean.weight.grad.abs().sum() > 0 and actor.log_std.weight.grad.abs().sum() > 0


def test_deterministic_mode_returns_tanh_of_the_mean():
    actor = _spread_actor(4, 3, 2.0, 3)
    x = torch.randn(10, 4)
    action, log_prob = actor(x, torch.Generator().manual_seed(0), deterministic=True)
    mean, _ = _heads(actor, x)
    assert log_prob is None
    assert torch.equal(action, torch.tanh(mean))
    sampled, _ = actor(x, torch.Generator().manual_seed(0))
    assert not torch.allclose(sampled, action, atol=1e-3), "sampling adds noise the mean lacks"


def test_log_std_stays_in_range_and_reaches_both_ends():
    """Read the std back from the samples (zero mean, float64, known noise): it lies in
    [exp(log_std_min), exp(log_std_max)] however extreme the log-std head's output is."""
    lo, hi = -3.0, 0.5
    torch.manual_seed(0)
    actor = SquashedGaussianActor(3, 4, (16,), (lo, hi)).double()
    with torch.no_grad():
        actor.mean.weight.zero_()
        actor.log_std.weight.normal_(0, 100.0)  # raw log-std outputs in the hundreds
    x = torch.randn(256, 3, dtype=torch.float64)
    action, _ = actor(x, torch.Generator().manual_seed(5))
    noise = torch.randn(action.shape, generator=torch.Generator().manual_seed(5)).double()
    keep = noise.abs() > 0.1  # std = atanh(a) / noise, well conditioned away from noise ~ 0
    log_std = torch.log(torch.atanh(action.detach())[keep] / noise[keep])
    assert log_std.min() >= lo - 1e-6 and log_std.max() <= hi + 1e-6
    assert log_std.min() < lo + 1e-3 and log_std.max() > hi - 1e-3, "saturates at both bounds"


# ---- the TD target --------------------------------------------------------------------------------

class Hooks:
    """A stand-in for the two method hooks the agent calls (not methods.method.Method): the actor
    sees only the first observation feature; the critic's action is the actor's output plus a
    stored base action (as a residual method would). Records the calls."""

    def __init__(self):
        self.calls = []

    def actor_input(self, obs, batch, next_state):
        self.calls.append(("actor_input", next_state))
        return obs[:, :1]

    def critic_action(self, actor_out, batch, next_state):
        self.calls.append(("critic_action", next_state))
        return actor_out + batch["next_base" if next_state else "base"]


class UpdateHooks(Hooks):
    """Plus the loss hooks ``update`` calls, both with their default SAC meaning."""

    def critic_loss_extra(self, agent, batch, generator):
        return 0.0

    def actor_loss(self, agent, batch, default, log_prob):
        return default


def _agent(**cfg):
    torch.manual_seed(0)
    cfg = {"hidden": (8,), "gamma": 0.9, "log_std_min": -20.0, "log_std_max": 2.0, **cfg}
    return SACAgent(SACConfig(**cfg), actor_in=1, actor_out=1, critic_obs=2, critic_act=1)


def _hand_built(agent, log_std_raw):
    """Actor mean = 0.1 s0 (raw log-std a constant); target critics Qbar_1 = s0 + 2a and
    Qbar_2 = 0.5 s0 - a, exact through the ReLU for s0 > -10 and |a| < 5."""
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.zero_()
        trunk = agent.actor.trunk[0][0]
        trunk.weight[0, 0], trunk.bias[0] = 1.0, 10.0    # h0 = s0 + 10
        agent.actor.mean.weight[0, 0], agent.actor.mean.bias[0] = 0.1, -1.0
        agent.actor.log_std.bias[0] = log_std_raw
        for member, (ws, wa, b) in zip(agent.critic_target.members, [(1.0, 2.0, -20.0), (0.5, -1.0, 0.0)]):
            for p in member.parameters():
                p.zero_()
            member[0].weight[0, 0], member[0].bias[0] = 1.0, 10.0   # h0 = s0 + 10
            member[0].weight[1, 2], member[0].bias[1] = 1.0, 5.0    # h1 = a + 5
            member[2].weight[0, 0], member[2].weight[0, 1], member[2].bias[0] = ws, wa, b


def _batch():
    return {"obs": torch.tensor([[0.0, 1.0], [1.0, -1.0], [2.0, 0.5], [-1.0, 0.0]]),
            "actor_out": torch.tensor([[0.1], [-0.2], [0.3], [0.0]]),
            "base": torch.tensor([[0.0], [0.1], [-0.1], [0.2]]),
            "next_obs": torch.tensor([[1.0, 7.0], [-2.0, 3.0], [4.0, 0.0], [-3.0, -1.0]]),
            "next_base": torch.tensor([[0.2], [-0.5], [0.0], [-0.5]]),
            "reward": torch.tensor([1.0, -0.5, 2.0, 0.25]),
            "terminated": torch.tensor([0.0, 1.0, 0.0, 0.0])}


def test_sac_target_by_hand_without_entropy():
    agent = _agent(entropy_backup=False)
    _hand_built(agent, log_std_raw=-100.0)  # std = exp(-20): a' = tanh(0.1 s0')
    hooks = Hooks()
    batch = _batch()
    y = agent.sac_target(batch, hooks, torch.tensor(0.7), torch.Generator().manual_seed(0))
    expected = []
    for s0, base, r, done in [(1.0, 0.2, 1.0, 0), (-2.0, -0.5, -0.5, 1), (4.0, 0.0, 2.0, 0), (-3.0, -0.5, 0.25, 0)]:
        a = math.tanh(0.1 * s0) + base
        expected.append(r + 0.9 * (1 - done) * min(s0 + 2 * a, 0.5 * s0 - a))
    # rows 0 and 2 take Qbar_2, row 3 takes Qbar_1; row 1 is terminal: y = r, no bootstrap
    assert y.tolist() == pytest.approx(expected, abs=1e-5)
    assert expected == pytest.approx([1.180299, -0.5, 3.458046, -3.874363], abs=1e-6)
    assert y[1].item() == -0.5
    assert hooks.calls == [("actor_input", True), ("critic_action", True)]
    # n-step rows bootstrap with their own discount (gamma^m) instead of gamma
    discount = torch.tensor([0.81, 0.9, 0.729, 0.9])
    y_n = agent.sac_target({**batch, "discount": discount}, hooks, torch.tensor(0.7), torch.Generator().manual_seed(0))
    bootstrap = (torch.tensor(expected) - batch["reward"]) / 0.9
    assert y_n.tolist() == pytest.approx((batch["reward"] + discount * bootstrap).tolist(), abs=1e-5)


def test_sac_target_subtracts_the_entropy_term_of_the_same_sample():
    agent = _agent(log_std_min=-5.0, log_std_max=1.0)
    _hand_built(agent, log_std_raw=0.0)  # log_std = -2 everywhere
    batch, beta = _batch(), 0.3
    y = agent.sac_target(batch, Hooks(), torch.tensor(beta), torch.Generator().manual_seed(7))
    agent.cfg.entropy_backup = False  # (a DDPG-style target, as ROT and FISH use)
    no_entropy = agent.sac_target(batch, Hooks(), torch.tensor(beta), torch.Generator().manual_seed(7))

    s0 = batch["next_obs"][:, :1].double()
    noise = torch.randn((4, 1), generator=torch.Generator().manual_seed(7)).double()
    mean, std = 0.1 * s0, math.exp(-2.0)
    u = mean + std * noise
    log_pi = (Normal(mean, std).log_prob(u) - torch.log(1 - torch.tanh(u) ** 2)).sum(-1)
    a = (torch.tanh(u) + batch["next_base"].double()).squeeze(-1)
    q = torch.minimum(s0.squeeze(-1) + 2 * a, 0.5 * s0.squeeze(-1) - a)
    alive = 1 - batch["terminated"].double()
    reward = batch["reward"].double()
    assert torch.allclose(y.double(), reward + 0.9 * alive * (q - beta * log_pi), atol=1e-5)
    assert torch.allclose(no_entropy.double(), reward + 0.9 * alive * q, atol=1e-5)
    assert y[1].item() == no_entropy[1].item() == -0.5, "a terminal row gets neither Q nor entropy"
    assert (y - no_entropy)[[0, 2, 3]].abs().min() > 0.1


def test_sac_target_with_random_networks_matches_plain_torch():
    agent = _agent(num_critics=3, log_std_min=-3.0, log_std_max=1.0)
    torch.manual_seed(1)
    with torch.no_grad():
        for p in [*agent.critic_target.parameters(), *agent.actor.parameters()]:
            p.normal_(0, 0.7)
    batch = _batch()
    beta = 0.25
    y = agent.sac_target(batch, Hooks(), torch.tensor(beta), torch.Generator().manual_seed(3))

    with torch.no_grad():
        action, log_pi = agent.actor(batch["next_obs"][:, :1], torch.Generator().manual_seed(3))
        x = torch.cat([batch["next_obs"], action + batch["next_base"]], -1)
        qs = [F.linear(F.relu(F.linear(x, m[0].weight, m[0].bias)), m[2].weight, m[2].bias).squeeze(-1)
              for m in agent.critic_target.members]
        q = torch.stack(qs).min(0).values
        online = agent.critic(x).min(0).values
    expected = batch["reward"] + 0.9 * (1 - batch["terminated"]) * (q - beta * log_pi)
    assert torch.allclose(y, expected, atol=1e-5)
    wrong = batch["reward"] + 0.9 * (1 - batch["terminated"]) * (online - beta * log_pi)
    assert not torch.allclose(y, wrong, atol=1e-3), "the target critics, not the online ones"


def test_rlpd_target_takes_the_min_over_a_random_subset_of_the_ensemble():
    """target_subset=2 of 5 critics: the min over the 2 drawn (after the actor's draw at s'),
    a different pair on the next update; target_subset=None is the min over all 5."""
    agent = _agent(num_critics=5, entropy_backup=False, target_subset=2)
    torch.manual_seed(1)
    with torch.no_grad():
        for p in [*agent.critic_target.parameters(), *agent.actor.parameters()]:
            p.normal_(0, 0.7)
    batch, gen = _batch(), torch.Generator().manual_seed(3)
    picks, targets = [], []
    for _ in range(2):
        ref = torch.Generator().set_state(gen.get_state())
        action, _ = agent.actor(batch["next_obs"][:, :1], ref)
        picks.append(torch.randperm(5, generator=ref)[:2])
        targets.append(agent.sac_target(batch, Hooks(), torch.tensor(0.0), gen))
        with torch.no_grad():
            q = agent.q(batch["next_obs"], action + batch["next_base"], target=True)
        expected = batch["reward"] + 0.9 * (1 - batch["terminated"]) * q[picks[-1]].min(0).values
        assert torch.allclose(targets[-1], expected, atol=1e-6)
        assert not torch.allclose(targets[-1], batch["reward"] + 0.9 * (1 - batch["terminated"]) * q.min(0).values)
    assert set(picks[0].tolist()) != set(picks[1].tolist())
    with pytest.raises(ValueError, match="target_subset"):
        SACConfig(num_critics=2, target_subset=3)


def test_actor_q_mean_averages_the_critics_in_the_actor_loss():
    agent = _agent(num_critics=3, actor_q="mean", init_entropy_coef=0.4)
    batch = _random_batch()
    old_actor = copy.deepcopy(agent.actor)
    out = agent.update(batch, UpdateHooks(), torch.Generator().manual_seed(9))
    gen = torch.Generator().manual_seed(9)
    torch.randn((len(batch["obs"]), 1), generator=gen)  # the target's draw at s'
    with torch.no_grad():
        action, log_pi = old_actor(batch["obs"][:, :1], gen)
        q = agent.q(batch["obs"], action + batch["base"])
    assert out["actor_loss"].item() == pytest.approx((0.4 * log_pi - q.mean(0)).mean().item(), rel=1e-5)
    assert out["actor_loss"].item() != pytest.approx((0.4 * log_pi - q.min(0).values).mean().item(), rel=1e-3)


# ---- one update -----------------------------------------------------------------------------------

def _random_batch(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, next_obs = torch.randn(n, 2, generator=g), torch.randn(n, 2, generator=g)
    return {"obs": obs, "next_obs": next_obs,
            "actor_out": torch.rand(n, 1, generator=g) * 2 - 1,
            "base": torch.rand(n, 1, generator=g) - 0.5, "next_base": torch.rand(n, 1, generator=g) - 0.5,
            "reward": obs[:, 0] - obs[:, 1] ** 2, "terminated": (torch.rand(n, generator=g) < 0.2).float()}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_update_reduces_the_critic_loss_on_a_fixed_batch(seed):
    """A fixed entropy coefficient, so the TD target only drifts with the slow targets and actor
    (autotuning from a near-deterministic fresh actor raises the coefficient, and the target with it)."""
    agent = _agent(critic_lr=3e-2, actor_lr=1e-3, tau=0.05, autotune=False, init_entropy_coef=0.05)
    batch, gen = _random_batch(seed=seed), torch.Generator().manual_seed(seed)
    losses = [agent.update(batch, UpdateHooks(), gen)["critic_loss"].item() for _ in range(30)]
    assert losses[-1] < 0.3 * losses[0], losses[::5]
    assert max(losses[-5:]) < min(losses[:5]), losses[::5]


def test_update_returns_the_critic_loss_it_minimised():
    """critic_loss = sum over critics of the batch-mean squared error to the TD target."""
    agent = _agent()
    batch, hooks = _random_batch(), UpdateHooks()
    with torch.no_grad():
        target = agent.sac_target(batch, hooks, agent.entropy_coef, torch.Generator().manual_seed(4))
        q = agent.q(batch["obs"], batch["actor_out"] + batch["base"])
    out = agent.update(batch, hooks, torch.Generator().manual_seed(4))
    assert out["critic_loss"].item() == pytest.approx(((q - target) ** 2).mean(1).sum().item(), rel=1e-5)
    assert out["q_mean"].item() == pytest.approx(q.mean().item(), rel=1e-5)


def test_update_actor_loss_is_beta_log_pi_minus_the_stepped_critics_min():
    """The actor term uses the online critics after their step, at a fresh sample from the same
    generator (after the target's draw), and the coefficient from before the update."""
    agent = _agent(init_entropy_coef=0.4)
    batch, hooks = _random_batch(), UpdateHooks()
    old_actor = copy.deepcopy(agent.actor)
    out = agent.update(batch, hooks, torch.Generator().manual_seed(9))
    gen = torch.Generator().manual_seed(9)
    torch.randn((len(batch["obs"]), 1), generator=gen)  # the target's draw at s'
    with torch.no_grad():
        action, log_pi = old_actor(batch["obs"][:, :1], gen)
        q = agent.q(batch["obs"], action + batch["base"]).min(0).values
    assert out["actor_loss"].item() == pytest.approx((0.4 * log_pi - q).mean().item(), rel=1e-5)
    assert out["log_prob"].item() == pytest.approx(log_pi.mean().item(), rel=1e-5)


def test_polyak_target_moves_exactly_tau_toward_the_updated_critic():
    agent = _agent(tau=0.3, critic_lr=1e-2)
    with torch.no_grad():
        for p in agent.critic_target.parameters():
            p.add_(torch.randn_like(p))  # start apart from the online critic
    before_target = [p.clone() for p in agent.critic_target.parameters()]
    before_online = [p.clone() for p in agent.critic.parameters()]
    agent.update(_random_batch(), UpdateHooks(), torch.Generator().manual_seed(0))
    online = list(agent.critic.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(online, before_online)), "the critic stepped"
    for old, new, theta in zip(before_target, agent.critic_target.parameters(), online):
        assert torch.allclose(new, old + 0.3 * (theta.detach() - old), atol=1e-6)
        assert not new.requires_grad


@pytest.mark.parametrize("target_entropy, direction", [(5.0, 1), (-50.0, -1)])
def test_entropy_coefficient_rises_when_entropy_is_below_target(target_entropy, direction):
    """Entropy -log pi below the target raises the coefficient; above it lowers it. Adam's first
    step moves log(coef) by almost exactly the learning rate."""
    agent = _agent(init_entropy_coef=0.5, target_entropy=target_entropy, critic_lr=1e-2)
    out = agent.update(_random_batch(), UpdateHooks(), torch.Generator().manual_seed(0))
    assert out["entropy_coef"].item() == pytest.approx(0.5)
    assert (-out["log_prob"].item() < target_entropy) == (direction == 1)
    assert agent.log_entropy_coef.item() - math.log(0.5) == pytest.approx(direction * 1e-2, rel=1e-3)
    # L = -log(coef) (log pi + target); loose, as the official code draws a fresh sample for it
    expected_loss = -math.log(0.5) * (out["log_prob"].item() + target_entropy)
    assert out["entropy_loss"].item() == pytest.approx(expected_loss, rel=0.05)


def test_entropy_coefficient_is_fixed_without_autotune():
    agent = _agent(init_entropy_coef=0.2, autotune=False, target_entropy=5.0)
    for _ in range(3):
        out = agent.update(_random_batch(), UpdateHooks(), torch.Generator().manual_seed(0))
    assert agent.entropy_coef.item() == pytest.approx(0.2) and out["entropy_loss"].item() == 0.0


def test_update_calls_the_hooks_for_data_target_and_actor():
    hooks = UpdateHooks()
    _agent().update(_random_batch(), hooks, torch.Generator().manual_seed(0))
    assert hooks.calls == [("actor_input", True), ("critic_action", True),   # target at s'
                           ("critic_action", False),                         # stored action at s
                           ("actor_input", False), ("critic_action", False)]  # actor term at s


# ---- EnsembleMLP ------------------------------------------------------------------------------------

@pytest.mark.parametrize("layer_norm", [False, True])
def test_frozen_ensemble_gives_the_same_values_and_no_weight_gradients(layer_norm):
    torch.manual_seed(0)
    net = EnsembleMLP(3, 4, (8, 8), layer_norm=layer_norm)
    norms = [m for m in net.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == (3 * 2 if layer_norm else 0)  # one per hidden layer of each member
    with torch.no_grad():
        for member in net.members:
            member[-1].weight.normal_()  # not the tiny init, so the outputs differ across members
        for norm in norms:  # not the identity affine, so the frozen path must apply it
            norm.weight.uniform_(0.5, 1.5)
            norm.bias.normal_()
    x = torch.randn(5, 4, requires_grad=True)
    frozen = net(x, frozen=True)
    assert frozen.shape == (3, 5)
    assert torch.allclose(frozen, net(x), atol=1e-6, rtol=0)
    assert frozen.std(0).min() > 1e-3, "members are independent networks"

    frozen.sum().backward()
    assert all(p.grad is None for p in net.parameters())
    x_grad_frozen, x.grad = x.grad.clone(), None
    net(x).sum().backward()
    assert torch.allclose(x.grad, x_grad_frozen, atol=1e-6), "the input gradient is unchanged"
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_entropy_lr_sets_the_coefficients_own_step():
    """Adam's first step moves log(coef) by ~its learning rate: entropy_lr, not critic_lr."""
    agent = _agent(init_entropy_coef=0.5, target_entropy=5.0, critic_lr=1e-4, entropy_lr=3e-2)
    agent.update(_random_batch(), UpdateHooks(), torch.Generator().manual_seed(0))
    assert agent.log_entropy_coef.item() - math.log(0.5) == pytest.approx(3e-2, rel=1e-3)


def test_a_critic_only_update_leaves_actor_and_coefficient_alone():
    agent = _agent(init_entropy_coef=0.5, target_entropy=5.0)
    actor, critic = copy.deepcopy(agent.actor.state_dict()), copy.deepcopy(agent.critic.state_dict())
    out = agent.update(_random_batch(), UpdateHooks(), torch.Generator().manual_seed(0), actor=False)
    assert all(torch.equal(v, agent.actor.state_dict()[k]) for k, v in actor.items())
    assert any(not torch.equal(v, agent.critic.state_dict()[k]) for k, v in critic.items())
    assert agent.entropy_coef.item() == pytest.approx(0.5) and out["actor_loss"].item() == 0.0
