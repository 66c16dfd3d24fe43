"""ROT: the fixed-std actor, the optimal-transport reward against a hand-written Sinkhorn and its
auto scale on a hand case, the soft Q-filter as ROT's code computes it, its noise and BC std in
env-action units, and real Door runs (the base fine-tuned on rewards from its critic trunk, a
fresh actor cloned first, exact resume)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bench.training import resolve
from methods.base.frozen import save_checkpoint
from methods.base.models import get_arch
from methods.ot_reward import OTRewarder
from methods.sac import FixedStdActor, SACConfig
from tasks.dataset import DemoDataset, Episode, NormStats
from tasks.errors import BenchError
from tests.conftest import extended_weights
from tests.methods.test_finetune import BET
from tests.methods.test_online import TINY, engine_for
from tests.methods.test_rlpd import DOOR, TANH_BASE, record_door


def test_the_fixed_std_actor_explores_with_its_std_and_clips_only_where_asked():
    torch.manual_seed(0)
    actor = FixedStdActor(3, 2, (16,), std=0.1, noise_clip=0.05)
    x = torch.randn(20000, 3) * 0.01
    mean, none = actor(x, deterministic=True)
    assert none is None and mean.abs().max() < 0.2
    action, log_prob = actor(x, torch.Generator().manual_seed(1))
    assert (action - mean).std().item() == pytest.approx(0.1, rel=0.03) and torch.equal(log_prob, torch.zeros(20000))
    clipped, _ = actor(x, torch.Generator().manual_seed(1), clip_noise=True)
    assert (clipped - mean).abs().max().item() == pytest.approx(0.05, abs=1e-6)
    with torch.no_grad():
        actor.mean.bias.fill_(5.0)  # tanh(mean) ~ 1: the sample is clamped at the bound ...
    out, _ = actor(x[:4], torch.Generator().manual_seed(2))
    assert out.max() <= 1.0
    out.sum().backward()  # ... and still passes its gradient to the mean (straight through)
    assert actor.mean.bias.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="fixed_std"):
        SACConfig(fixed_std=0.0)


def sinkhorn_by_hand(cost: np.ndarray, epsilon: float, iters: int) -> np.ndarray:
    kernel = np.exp(-cost / epsilon)
    a, b = np.full(len(cost), 1 / len(cost)), np.full(cost.shape[1], 1 / cost.shape[1])
    u, v = np.ones_like(a), np.ones_like(b)
    for _ in range(iters):  # the column scaling first, then the row one
        v = b / (kernel.T @ u)
        u = a / (kernel @ v)
    return u[:, None] * kernel * v[None]


def rot_engine(path, dataset, overrides=(), steps=800, arch="bet"):
    kwargs = BET if arch == "bet" else {}
    return engine_for(path, "rot", ["sac.critic_trunk=8", "method.trunk_refresh=400", *overrides], steps=steps,
                      arch=arch, demos=dataset, **kwargs, **TANH_BASE)


def test_the_ot_reward_is_sinkhorns_cost_against_the_closest_demo():
    dataset, _ = record_door()
    rewarder = OTRewarder(dataset)  # default features: z-scored observations
    demo = dataset.episodes[0]
    frames = np.concatenate([demo.observations, demo.final_observation[None]])
    own = rewarder.frame_rewards(frames)
    other = rewarder.frame_rewards(frames + np.random.default_rng(0).normal(0, 1.0, frames.shape))
    assert own.sum() > other.sum()  # a demo's own states are the cheapest to transport
    expected = None
    for e in dataset.episodes:  # by hand: cosine cost of z-scored frames, the demo of largest total
        y = (np.concatenate([e.observations, e.final_observation[None]]) - rewarder.obs_mean) / rewarder.obs_std
        x = (frames - rewarder.obs_mean) / rewarder.obs_std
        x, y = x / np.linalg.norm(x, axis=1, keepdims=True), y / np.linalg.norm(y, axis=1, keepdims=True)
        cost = 1 - x @ y.T
        rewards = -(sinkhorn_by_hand(cost, 0.01, 100) * cost).sum(1)
        expected = rewards if expected is None or rewards.sum() > expected.sum() else expected
    np.testing.assert_allclose(own, expected, rtol=1e-6, atol=1e-9)


def test_the_auto_scale_makes_the_first_episode_total_10_on_a_hand_case():
    # demo features e1, e2; an episode at e1 twice: cost [[0, 1], [0, 1]], half the mass must move
    # at cost 1, a quarter from each frame: frame rewards -0.25, -0.25, total -0.5, scale 10 / 0.5
    e1, e2 = np.eye(2, dtype=np.float32)
    demo = Episode(np.stack([e1]), np.zeros((1, 1), np.float32), np.zeros(1, np.float32), final_observation=e2)
    rewarder = OTRewarder(DemoDataset([demo]), encode=lambda x: x)
    np.testing.assert_allclose(rewarder.frame_rewards(np.stack([e1, e1])), [-0.25, -0.25], atol=1e-6)
    rows = {"obs": torch.from_numpy(e1[None]), "next_obs": torch.from_numpy(e1[None]), "reward": torch.zeros(1)}
    out = rewarder.relabel(rows)
    assert rewarder.scale == pytest.approx(20.0, rel=1e-5)
    assert out["reward"].tolist() == pytest.approx([-5.0], rel=1e-5)  # the transition into frame 1


def test_the_q_filter_compares_the_bc_actors_mean_with_the_very_sample_the_actor_loss_scores(tmp_path):
    # ROT's rule (potil.py, update_actor): lambda = mean 1[min Q(s, mean of pi_BC) > min Q(s, a)],
    # a the clipped sample whose Q the actor loss maximises
    dataset, _ = record_door()
    engine = rot_engine(tmp_path, dataset, arch="mlp")
    method, agent = engine.method, engine.agent
    obs = torch.randn(64, 39, generator=torch.Generator().manual_seed(3)) * 0.1
    batch = {"obs": obs, "window": obs}  # the tiny base: identity normalisation, one-frame window
    generator = torch.Generator().manual_seed(0)
    agent._actor_update(batch, method, generator, agent.entropy_coef)  # the first update freezes pi_BC (the base)
    with torch.no_grad():
        for name, p in agent.actor.named_parameters():
            if "lora_B" in name:
                p.add_(torch.randn(p.shape, generator=generator) * 0.3)  # move the learned actor away from it
    q, demo_nll, scored, nlls = agent.q, method._demo_nll, [], []

    def spy_q(o, action, target=False, frozen=False):
        if frozen:  # the actor loss's Q (weights detached): the action it scores
            scored.append(action.detach().clone())
        return q(o, action, target=target, frozen=frozen)

    def spy_nll(a, size):
        nlls.append(demo_nll(a, size))
        return nlls[-1]

    agent.q, method._demo_nll = spy_q, spy_nll
    losses = agent._actor_update(batch, method, generator, agent.entropy_coef)
    agent.q, method._demo_nll = q, demo_nll
    (a_pi,) = scored
    with torch.no_grad():
        a_bc = method.bc_actor(obs, deterministic=True)[0]
        q_bc, q_pi = q(obs, a_bc).min(0).values, q(obs, a_pi).min(0).values
    lam = (q_bc > q_pi).float().mean()
    assert method._lambda == lam and 0 < lam < 1
    expected = (1 - lam) * -q_pi.mean() + 0.03 * lam * nlls[0]
    assert losses["actor_loss"].item() == pytest.approx(expected.item(), rel=1e-5)
    engine.close()


def scaled_base(tmp_path, half: np.ndarray, center: np.ndarray):
    """A tiny modified MLP base (tanh head, actions x0.5) whose demo action range is ``center +-
    half`` per dimension, its head zeroed: it acts at ``center``."""
    model_cls, config_cls = get_arch("mlp")
    torch.manual_seed(0)
    model = model_cls(39, 28, config_cls(**TANH_BASE))
    with torch.no_grad():
        model.net[-1].weight.zero_()
        model.net[-1].bias.zero_()
    stats = NormStats(np.zeros(39, np.float32), np.ones(39, np.float32), np.zeros(28, np.float32),
                      np.ones(28, np.float32), (center - half).astype(np.float32), (center + half).astype(np.float32))
    return save_checkpoint(tmp_path / "scaled.pt", model, stats, DOOR)


def test_rots_noise_std_and_clip_and_its_bc_std_are_rots_in_env_action_units_on_the_modified_base(tmp_path):
    dataset, _ = record_door()
    half, center = np.where(np.arange(28) < 14, 1.0, 0.8), np.where(np.arange(28) < 14, 0.0, 0.2)
    engine = engine_for(tmp_path, "rot", ["sac.critic_trunk=8"], arch="mlp", ckpt=scaled_base(tmp_path, half, center),
                        demos=dataset)
    method, actor = engine.method, engine.agent.actor
    assert actor.model.action_scale == 0.5
    x = torch.randn(20000, 39, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        mean = actor.env_action(actor(x, deterministic=True)[0])
        noise = actor.env_action(actor(x, torch.Generator().manual_seed(1))[0]) - mean
        clipped = actor.env_action(actor(x, torch.Generator().manual_seed(1), clip_noise=True)[0]) - mean
    assert torch.allclose(mean, torch.tensor(center, dtype=torch.float32).expand_as(mean))  # inside the bounds
    np.testing.assert_allclose(noise.std(0).numpy(), 0.1, rtol=0.03)  # ROT's std, every dimension
    np.testing.assert_allclose(clipped.abs().amax(0).numpy(), 0.3, atol=1e-5)  # and its clip
    # the BC term: -log N(a_demo; mu, 0.1) of env actions
    state = method.generator.get_state()
    nll = method._demo_nll(engine.agent, 32)
    method.generator.set_state(state)
    idx = torch.randint(0, len(method.demo_in), (32,), generator=method.generator)
    mu = torch.tensor(center, dtype=torch.float32).expand(32, 28)  # the zeroed head's env action
    expected = -torch.distributions.Normal(mu, 0.1).log_prob(method.demo_act[idx][:, -1]).sum(-1).mean()
    assert nll.item() == pytest.approx(expected.item(), rel=1e-5)
    engine.close()


def test_rot_fine_tunes_the_base_on_transport_rewards_from_its_critic_trunk_and_resumes_exactly(tmp_path):
    dataset, _ = record_door()
    config = resolve(DOOR, "rot", "bet", overrides=TINY)
    assert config.sac.fixed_std == 0.1 and config.sac.n_step == 3 and not config.sac.entropy_backup
    assert config.sac.critic_trunk == 50
    with pytest.raises(BenchError, match="fixed-std actor"):
        rot_engine(tmp_path / "sac", dataset, ["sac.fixed_std=null"])
    whole = rot_engine(tmp_path / "whole", dataset)
    method = whole.method
    assert method.demo_act.shape[1:] == (3, 28)  # the BC term covers BeT's whole output window
    whole.run()
    assert whole.eval_rows[0]["policy"] == "base" and whole.eval_rows[0]["updates"] == 0  # no BC phase
    assert method.bc_actor is not None and method.trunk_target is not None
    # the reward's features are the target critic trunk's copy, not the observations
    frames = dataset.episodes[0].observations[:4]
    with torch.no_grad():
        expected = method.trunk_target(torch.from_numpy(frames)).numpy()
    np.testing.assert_allclose(method.rewarder.encode(frames), expected)
    assert method._refreshed_at >= 400  # refreshed at least once after the first episodes
    rewards = whole.buffer.data["reward"][:len(whole.buffer)]
    assert (rewards <= 0).all() and not torch.isin(rewards, torch.tensor([0.0, -1.0])).all()  # transport, not success
    assert len(whole.buffer) == whole.count.decisions  # every held episode stored once, cut ones too
    assert method.rewarder.scale > 0 and math.isfinite(method.rewarder.scale)
    weights = torch.cat([p.flatten() for p in whole.agent.parameters()])
    whole.close()
    assert torch.equal(extended_weights(lambda steps: rot_engine(tmp_path / "part", dataset, steps=steps), 400, 800),
                       weights)


def test_rot_with_a_fresh_actor_clones_the_demos_first(tmp_path):
    recorded, _ = record_door()
    # actions a function of the state, so that cloning them can succeed
    dataset = DemoDataset([Episode(e.observations, np.tanh(3 * e.observations[:, :28]), e.rewards,
                                   final_observation=e.final_observation) for e in recorded.episodes])
    engine = rot_engine(tmp_path, dataset, ["method.actor=fresh", "method.bc_updates=200"], arch="mlp")
    demo_in, demo_act = engine.method.demo_in, engine.method.demo_act[:, -1]
    with torch.no_grad():
        before = (engine.agent.actor(demo_in, deterministic=True)[0] - demo_act).pow(2).mean()
    engine.run()
    assert engine.eval_rows[0]["updates"] == 200 and engine.eval_rows[0]["policy"] == "learned"
    with torch.no_grad():
        after = (engine.method.bc_actor(demo_in, deterministic=True)[0] - demo_act).pow(2).mean()
    assert after < 0.5 * before
    engine.close()
