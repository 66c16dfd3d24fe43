"""DIPO on a Diffusion Policy base (``methods.dipo``, ``methods/plugins/dipo.py``): the action
gradient raises Q within its clip and bounds, LoRA sits on every U-Net layer and starts at zero,
the untrained actor acts as the base, an update improves only the memory's executed slice while
the critic keeps the executed actions, and runs resume exactly (real Door env, tiny bases)."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from methods.base.models import DiffusionConfig, DiffusionPolicy
from methods.dipo import action_gradient
from methods.finetune import add_adapters
from methods.method import EVAL, EVAL_BASE
from tests.conftest import extended_weights
from tests.methods.test_finetune import recorded_evaluation
from tests.methods.test_online import engine_for

DP = {"down_dims": (8, 16), "kernel": 3, "groups": 4, "step_embed": 8, "pred_horizon": 8}


def dipo_engine(path, overrides=(), steps=1200):
    return engine_for(path, "dipo", overrides, steps=steps, arch="diffusion", **DP)


def test_the_action_gradient_raises_q_on_a_quadratic_critic_within_its_clip_and_bounds():
    goal = torch.tensor([[0.5, -0.25, 0.9]])
    start = torch.zeros(4, 3)

    def q(a):  # a known concave critic, best at ``goal``
        return -((a - goal) ** 2).sum(-1)

    improved = action_gradient(q, start, steps=20, lr=0.03, max_norm=10.0)
    assert (q(improved) > q(start)).all()
    assert not improved.requires_grad
    # Adam moves each coordinate by about lr per step toward the goal, never past 20 lr
    assert (improved - start).abs().max() <= 20 * 0.03 + 1e-6
    # the clip binds: with a tiny max norm the gradient falls below Adam's eps and the actions barely move
    clipped = action_gradient(q, start, steps=20, lr=0.03, max_norm=1e-9)
    assert (clipped - start).abs().max() < 1e-3 < (improved - start).abs().max()
    # actions stay in [-1, 1] even when the critic's best lies outside
    far = action_gradient(lambda a: -((a - 5.0) ** 2).sum(-1), torch.full((2, 3), 0.99), steps=5, lr=0.03,
                          max_norm=10.0)
    assert far.max() == 1.0


def test_lora_sits_on_every_unet_layer_starts_at_zero_and_the_untrained_actor_samples_as_the_base():
    torch.manual_seed(0)
    base = DiffusionPolicy(5, 3, DiffusionConfig(**DP)).eval()
    layers = sum(isinstance(m, (nn.Linear, nn.Conv1d, nn.ConvTranspose1d)) for m in base.modules())
    actor = copy.deepcopy(base)
    adapters = add_adapters(actor, rank=4, alpha=8)
    assert len(adapters) == layers  # every Linear, Conv1d and ConvTranspose1d of the U-Net
    trainable = {n for n, p in actor.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    assert all(float(p.detach().abs().max()) == 0 for n, p in actor.named_parameters() if "lora_B" in n)
    obs = torch.randn(6, 2 * 5)
    same = base.sample(obs, torch.Generator().manual_seed(3)), actor.sample(obs, torch.Generator().manual_seed(3))
    assert torch.equal(*same)
    loss = actor.loss(obs, torch.rand(6, DP["pred_horizon"], 3) * 2 - 1, torch.Generator().manual_seed(4))
    loss.backward()
    grads = {n for n, p in actor.named_parameters() if p.grad is not None and float(p.grad.abs().max()) > 0}
    assert grads and grads <= trainable and any("lora_A" in n for n in trainable)


def test_the_merged_target_copy_samples_as_the_adapted_model_and_follows_its_adapters():
    from methods.finetune import MergedCopy

    torch.manual_seed(0)
    base = DiffusionPolicy(5, 3, DiffusionConfig(**DP)).eval()
    adapted = copy.deepcopy(base)
    add_adapters(adapted, rank=4, alpha=8)
    merged = MergedCopy(adapted, copy.deepcopy(base))
    obs = torch.randn(6, 2 * 5)
    for _ in range(2):  # the adapters move (as the Polyak target's do): the refreshed copy follows
        with torch.no_grad():
            for name, p in adapted.named_parameters():
                if "lora_" in name:
                    p.add_(torch.randn_like(p) * 0.05)
        want = adapted.sample(obs, torch.Generator().manual_seed(1))
        got = merged.refresh().sample(obs, torch.Generator().manual_seed(1))
        assert not torch.equal(want, base.sample(obs, torch.Generator().manual_seed(1)))
        assert torch.allclose(got, want, atol=1e-4)
    assert all(not p.requires_grad for p in merged.model.parameters())


def test_the_untrained_dipo_actor_evaluated_as_the_learned_policy_is_the_base(tmp_path):
    engine = dipo_engine(tmp_path, steps=600)
    method = engine.method
    assert method.base_at_step0 and not method.random_warmup
    noise = method.eval_base.generator.get_state()
    base_metrics, base_actions = recorded_evaluation(engine, EVAL_BASE)
    method.eval_generator.set_state(noise)  # the same diffusion noise for the actor
    mine_metrics, mine_actions = recorded_evaluation(engine, EVAL)
    assert mine_metrics == base_metrics
    assert torch.equal(mine_actions, base_actions.clamp(-1, 1))  # the env clips the base's actions
    engine.close()


def test_an_update_improves_only_the_memorys_executed_slice_and_the_critic_keeps_the_executed_actions(tmp_path):
    engine = dipo_engine(tmp_path)
    method, agent = engine.method, engine.agent
    engine.obs = engine.env.reset()
    for _ in range(6):
        engine.store_transition(*engine.collect()[:3])
    n, executed = len(engine.buffer), method.executed
    memory = method.memory.rows.data["sequence"][:n].view(n, -1, method.act_dim).clone()
    executed_actions = engine.buffer.data["actor_out"][:n].clone()
    assert len(method.memory) == n
    assert torch.equal(memory[:, executed].flatten(1), executed_actions)  # the two stores start equal
    losses = agent.update(engine._sample(), method, engine.generator)
    after = method.memory.rows.data["sequence"][:n].view(n, -1, method.act_dim)
    changed = (after != memory).any(2)  # (rows, positions)
    assert changed[:, executed].any()
    outside = torch.ones(after.shape[1], dtype=torch.bool)
    outside[executed] = False
    assert not changed[:, outside].any()  # the predicted-but-unexecuted actions stay as sampled
    assert torch.equal(engine.buffer.data["actor_out"][:n], executed_actions)  # the critic's store is untouched
    assert float(losses["action_gain"]) > 0 and float(losses["actor_loss"]) > 0
    trainable = [p for p in agent.actor.parameters() if p.requires_grad]
    assert all(p.grad is not None for p in trainable)
    engine.close()


@pytest.mark.parametrize("arch", ["mlp", "bet"])
def test_dipo_refuses_other_bases_before_any_work_and_all_runs_it_on_diffusion(arch):
    from bench.sweep import expand
    from bench.training import resolve
    from tasks.errors import BenchError

    with pytest.raises(BenchError, match=r"dipo fine-tunes a Diffusion Policy base \(--base diffusion\)"):
        resolve("adroit/Door", "dipo", arch)
    specs, skipped = expand("all", "adroit/Door", 1, base=arch)
    assert "dipo" not in {s.method for s in specs}
    assert any(name.endswith(" dipo") and "--base diffusion" in why for name, why in skipped)
    specs, _ = expand("all", "adroit/Door", 1, base="diffusion")
    assert "dipo" in {s.method for s in specs}


def test_a_resumed_dipo_run_ends_where_an_uninterrupted_one_does(tmp_path):
    def make(name):
        return lambda steps: dipo_engine(tmp_path / name, steps=steps)
    whole = extended_weights(make("whole"), 1200, 1200)
    assert torch.equal(extended_weights(make("part"), 800, 1200), whole)
