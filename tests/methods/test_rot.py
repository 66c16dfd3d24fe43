"""ROT: the fixed-std actor, the optimal-transport reward against a hand-written Sinkhorn, the
soft Q-filter, and a real Door run (BC phase, relabelled episodes, exact resume)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bench.rundir import RunFiles
from bench.training import build_engine, resolve
from methods.sac import FixedStdActor, SACConfig
from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError
from tests.conftest import extended_weights
from tests.methods.test_online import TINY
from tests.methods.test_rlpd import DOOR, record_door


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


def rot_engine(path, dataset, overrides=(), steps=800):
    config = resolve(DOOR, "rot", None, seed=0, steps=steps, overrides=[*TINY, "method.bc_updates=200", *overrides])
    return build_engine(config, RunFiles(path / "run"), progress=False, demos=lambda num: dataset)


def test_the_ot_reward_is_sinkhorns_cost_against_the_closest_demo(tmp_path):
    dataset, _ = record_door()
    engine = rot_engine(tmp_path, dataset)
    method = engine.method
    demo = dataset.episodes[0]
    frames = np.concatenate([demo.observations, demo.final_observation[None]])
    rewarder = method.rewarder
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
    engine.close()


def test_the_q_filter_weighs_bc_by_where_the_critic_prefers_the_bc_actor(tmp_path):
    dataset, _ = record_door()
    engine = rot_engine(tmp_path, dataset)
    method, agent = engine.method, engine.agent
    batch = {"obs": torch.randn(64, 39) * 0.1}
    method.actor_loss(agent, batch, torch.tensor(0.0), None)  # the first call freezes the BC actor
    with torch.no_grad():
        agent.actor.mean.bias.add_(0.5)  # move the learned actor away from it
        q_bc = agent.q(batch["obs"], method.bc_actor(batch["obs"], deterministic=True)[0]).min(0).values
        q_pi = agent.q(batch["obs"], agent.actor(batch["obs"], deterministic=True)[0]).min(0).values
    default = torch.tensor(-2.0)
    gen = method.generator.get_state()
    loss = method.actor_loss(agent, batch, default, None)
    lam = (q_bc > q_pi).float().mean()
    method.generator.set_state(gen)
    nll = method._demo_nll(agent, 64)
    assert method._lambda == lam and 0 < lam < 1
    assert loss.item() == pytest.approx(((1 - lam) * default + 0.03 * lam * nll).item(), rel=1e-6)
    engine.close()


def test_rot_clones_first_rewards_episodes_by_transport_and_resumes_exactly(tmp_path):
    recorded, _ = record_door()
    # actions a function of the state, so that cloning them can succeed
    dataset = DemoDataset([Episode(e.observations, np.tanh(3 * e.observations[:, :28]), e.rewards,
                                   final_observation=e.final_observation) for e in recorded.episodes])
    config = resolve(DOOR, "rot", None, overrides=TINY)
    assert config.sac.fixed_std == 0.1 and config.sac.n_step == 3 and not config.sac.entropy_backup
    with pytest.raises(BenchError, match="fixed-std actor"):
        rot_engine(tmp_path / "sac", recorded, ["sac.fixed_std=null"])
    whole = rot_engine(tmp_path / "whole", dataset)
    demo_obs, demo_act = whole.method.demo_obs, whole.method.demo_act
    with torch.no_grad():
        before = (whole.agent.actor(demo_obs, deterministic=True)[0] - demo_act).pow(2).mean()
    whole.run()
    assert whole.eval_rows[0]["updates"] == 200  # step 0 evaluates the BC actor
    with torch.no_grad():
        after = (whole.method.bc_actor(demo_obs, deterministic=True)[0] - demo_act).pow(2).mean()
    assert after < 0.5 * before
    rewards = whole.buffer.data["reward"][:len(whole.buffer)]
    assert (rewards <= 0).all() and not torch.isin(rewards, torch.tensor([0.0, -1.0])).all()  # transport, not success
    assert len(whole.buffer) == whole.count.decisions  # every held episode stored once, cut ones too
    assert whole.method.rewarder.scale > 0 and math.isfinite(whole.method.rewarder.scale)
    weights = torch.cat([p.flatten() for p in whole.agent.parameters()])
    whole.close()
    assert torch.equal(extended_weights(lambda steps: rot_engine(tmp_path / "part", dataset, steps=steps), 400, 800),
                       weights)
