"""The PPO backbone (``--set backbone=ppo``): GAE and the clipped objective against values
computed by hand, the squashed log-prob as the sampler's inverse, and real Door runs of Policy
Decorator and ppo_finetune (rollouts, masked decisions out of the policy loss, exact resume)."""

from __future__ import annotations

import math

import pytest
import torch

from bench.sweep import expand
from bench.training import resolve
from methods.ppo import clipped_surrogate, gae, squashed_log_prob
from methods.sac import squashed_sample
from tasks.errors import BenchError
from tests.conftest import extended_weights
from tests.methods.test_online import engine_for
from tests.methods.test_rlpd import TANH_BASE

PPO = ["backbone=ppo", "ppo.rollout=50", "ppo.epochs=2", "ppo.minibatch=32", "ppo.hidden=[32,32]"]


def test_gae_on_a_tiny_trajectory_equals_the_hand_computation():
    gamma, lam = 0.9, 0.5
    # one env, four decisions: an episode ends (terminated) at t = 1, the next is cut (truncated) at t = 3
    reward = torch.tensor([[-1.0], [0.0], [-1.0], [-1.0]])
    value = torch.tensor([[-2.0], [-1.0], [-3.0], [-2.5]])
    next_value = torch.tensor([[-1.0], [-9.0], [-2.5], [-4.0]])
    terminated = torch.tensor([[0.0], [1.0], [0.0], [0.0]])
    end = torch.tensor([[0.0], [1.0], [0.0], [1.0]])
    adv, ret = gae(reward, value, next_value, terminated, end, gamma, lam)
    d0 = -1 + 0.9 * -1.0 - -2.0          # 0.1
    d1 = 0.0 - -1.0                      # terminated: no bootstrap, 1.0
    d2 = -1 + 0.9 * -2.5 - -3.0          # -0.25
    d3 = -1 + 0.9 * -4.0 - -2.5          # truncated: bootstraps from V(s'), -2.1
    a3, a2 = d3, d2 + 0.45 * d3          # the cut stops the recursion after t = 3 ...
    a1 = d1                              # ... and the episode's end after t = 1
    a0 = d0 + 0.45 * a1
    assert adv[:, 0].tolist() == pytest.approx([a0, a1, a2, a3])
    assert ret[:, 0].tolist() == pytest.approx([a0 - 2.0, a1 - 1.0, a2 - 3.0, a3 - 2.5])


def test_the_clipped_objective_takes_the_pessimistic_side_of_the_clip():
    old = torch.zeros(4)
    log_prob = torch.log(torch.tensor([1.5, 0.5, 1.5, 0.5]))  # ratios 1.5, 0.5, 1.5, 0.5
    advantage = torch.tensor([2.0, 2.0, -2.0, -2.0])
    # min(r A, clip(r, 0.8, 1.2) A): 1.2*2, 0.5*2, 1.5*-2, 0.8*-2
    expected = -(2.4 + 1.0 - 3.0 - 1.6) / 4
    assert clipped_surrogate(log_prob, old, advantage, 0.2).item() == pytest.approx(expected)
    weight = torch.tensor([1.0, 0.0, 1.0, 0.0])  # rows without a policy gradient
    assert clipped_surrogate(log_prob, old, advantage, 0.2, weight).item() == pytest.approx(-(2.4 - 3.0) / 2)


def test_the_squashed_log_prob_inverts_the_sampler():
    mean, log_std = torch.randn(500, 3) * 0.5, torch.full((500, 3), -1.0)
    action, log_prob = squashed_sample(mean, log_std, torch.Generator().manual_seed(0))
    assert torch.allclose(squashed_log_prob(mean, log_std, action), log_prob, atol=1e-3)


def test_policy_decorator_on_ppo_learns_from_rollouts_without_its_masked_decisions_and_resumes_exactly(tmp_path):
    engine = engine_for(tmp_path / "one", "policy_decorator", [*PPO, "method.H=400"], steps=600)
    assert type(engine.agent).__name__ == "PPOAgent" and engine.buffer.capacity == 100
    engine.run()
    assert engine.count.updates == 600 // 100 * 2 * math.ceil(100 / 32)  # 6 rollouts, 2 epochs of 4 minibatches
    rows = {k: v[:len(engine.buffer)] for k, v in engine.buffer.data.items()}
    assert set(rows["used"].unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(engine.method.ppo_weight(rows), rows["used"])
    assert (rows["actor_out"][rows["used"] == 0] == 0).all()  # masked: the base alone was executed
    engine.close()

    def make(name):  # rollouts of 60 rows: the checkpoint at 400 env steps falls inside one
        return lambda steps: engine_for(tmp_path / name, "policy_decorator", [*PPO, "method.H=400", "ppo.rollout=30"],
                                        steps=steps)
    whole = extended_weights(make("whole"), 800, 800)
    assert torch.equal(extended_weights(make("part"), 400, 800), whole)


def test_ppo_finetune_starts_at_the_base_and_the_backbones_are_checked_before_work(tmp_path):
    engine = engine_for(tmp_path, "ppo_finetune", PPO, steps=200, **TANH_BASE)
    obs = engine.eval_env.reset()
    engine.method.reset_eval(torch.ones(len(obs), dtype=torch.bool))
    base = engine.method.eval_act(obs, "eval_base")
    engine.method.reset_eval(torch.ones(len(obs), dtype=torch.bool))
    assert torch.equal(engine.method.eval_act(obs, "eval"), base.clamp(-1, 1))
    engine.run()
    assert engine.count.updates > 0
    engine.close()
    with pytest.raises(BenchError, match=r"ppo_finetune runs on the ppo backbone \(--set backbone=ppo\)"):
        resolve("adroit/Door", "ppo_finetune", "mlp")
    with pytest.raises(BenchError, match="jsrl runs on the sac backbone, not ppo"):
        resolve("adroit/Door", "jsrl", "mlp", overrides=["backbone=ppo"])
    with pytest.raises(BenchError, match="unknown backbone"):
        resolve("adroit/Door", "policy_decorator", "mlp", overrides=["backbone=td3"])
    specs, skipped = expand("all", "adroit/Door", 1, base="mlp", overrides=["backbone=ppo"])
    ran = {s.method for s in specs}  # (plugins other tests registered may run on PPO too)
    assert {"base", "policy_decorator", "ppo_finetune", "residual_rl"} <= ran
    sac_only = {"jsrl", "sac", "sac_finetune", "rlpd", "calql", "rot", "fish"}
    assert not ran & sac_only and sac_only <= {name.split()[1] for name, _ in skipped}
    specs, _ = expand("policy_decorator,residual_rl,ppo_finetune", "adroit/Door", 2, base="mlp",
                      overrides=["backbone=ppo"])
    assert len(specs) == 6
