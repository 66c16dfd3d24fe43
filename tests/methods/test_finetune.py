"""The fine-tunable base actor (``methods.finetune``) that sac_finetune, rlpd, calql and rot
share: it starts exactly at the base, LoRA sits where the paper puts it and alone learns, a
saturated base action still gets a gradient on the modified base, the stored windows are the
ones the base acted on, and runs resume exactly (real Door env, tiny bases)."""

from __future__ import annotations

import pytest
import torch

from methods.method import EVAL, EVAL_BASE, EXPLORE
from tasks.errors import BenchError
from tests.conftest import extended_weights
from tests.methods.test_online import engine_for
from tests.methods.test_rlpd import TANH_BASE, record_door

BET = {"context": 3, "layers": 2, "embed": 16, "heads": 2}


def recorded_evaluation(engine, mode):
    """(metrics, every action) of one evaluation of ``mode`` on the engine's fixed seeds."""
    actions, act = [], engine.method.eval_act

    def recording(obs, m):
        out = act(obs, m)
        actions.append(out.clone())
        return out

    engine.method.eval_act = recording
    result = engine.evaluate(mode)
    engine.method.eval_act = act
    return result.metrics(), torch.cat(actions)


@pytest.mark.parametrize("method", ["sac_finetune", "rlpd", "rot", "ppo_finetune"])
@pytest.mark.parametrize("arch, kwargs", [("mlp", {}), ("bet", BET)])
def test_the_untrained_actor_evaluated_as_the_learned_policy_is_the_base(tmp_path, method, arch, kwargs):
    dataset, _ = record_door()
    overrides = ["backbone=ppo"] if method == "ppo_finetune" else []
    engine = engine_for(tmp_path, method, overrides, steps=600, arch=arch, demos=dataset, **kwargs, **TANH_BASE)
    assert engine.method.pretrain_updates == 0 and engine.method.base_at_step0
    base_metrics, base_actions = recorded_evaluation(engine, EVAL_BASE)
    mine_metrics, mine_actions = recorded_evaluation(engine, EVAL)
    assert mine_metrics == base_metrics
    # the actor acts in the env's bounds, where the env clips the base's actions; an MLP actor
    # equals its base bit for bit, step for step; a BeT actor's attention runs off torch's eval
    # fast path, so its floats differ at 1e-6 and the simulated trajectories part later on
    base_actions = base_actions.clamp(-1, 1)
    if arch == "mlp":
        assert torch.equal(mine_actions, base_actions)
    else:
        first = engine.eval_env.num_envs * 3  # the first three steps of every evaluation env
        assert torch.allclose(mine_actions[:first], base_actions[:first], rtol=0, atol=1e-5)
    engine.close()


def test_lora_sits_on_bets_attention_and_offset_head_starts_at_zero_and_alone_learns(tmp_path):
    engine = engine_for(tmp_path, "sac_finetune", ["method.init_log_std=-2"], arch="bet", **BET, **TANH_BASE)
    actor = engine.agent.actor
    assert actor.adapters == ["gpt.layers.0.self_attn", "gpt.layers.1.self_attn", "head (offset outputs)"]
    trainable = {n for n, p in actor.named_parameters() if p.requires_grad}
    for layer in (0, 1):  # the fused q/k/v projection and the output projection of each attention block
        prefix = f"model.gpt.layers.{layer}.self_attn"
        assert {f"{prefix}.{n}" for n in ("lora_A", "lora_B", "out_lora_A", "out_lora_B")} <= trainable
    assert {"model.head.lora_A", "model.head.lora_B", "log_std"} <= trainable
    assert all("lora_" in n or n == "log_std" for n in trainable)  # linear1/2, embeddings, norms frozen
    assert all(p.abs().sum() == 0 for n, p in actor.named_parameters() if "lora_B" in n)
    head = actor.model.head
    assert head.lora_B.shape[0] == head.base.out_features - actor.model.config.clusters  # offsets only
    frozen = {n: p.clone() for n, p in actor.named_parameters() if not p.requires_grad}
    engine.run()
    after = dict(actor.named_parameters())
    assert all(torch.equal(after[n], p) for n, p in frozen.items()), "the base weights stay frozen"
    assert any(after[n].abs().sum() > 0 for n in trainable if "lora_B" in n), "adapters moved off B = 0"
    engine.close()


def test_a_saturated_base_action_gets_a_gradient_on_the_modified_base_and_none_on_a_plain_head(tmp_path):
    grads = {}
    for name, kwargs in (("plain", {}), ("tanh", TANH_BASE)):
        engine = engine_for(tmp_path / name, "sac_finetune", arch="mlp", **kwargs)
        actor = engine.agent.actor
        last = actor.model.net[-1].base_layer
        with torch.no_grad():  # action dim 0 at the env's bound, 1.0 (identity normalisation)
            last.weight[0] = 0.0
            last.bias[0] = 5.0 if name == "plain" else float(torch.atanh(torch.tensor(0.5)))  # tanh: 0.5 / 0.5
        x = torch.randn(4, 39) * 0.01
        assert torch.allclose(actor.env_action(actor(x, deterministic=True)[0])[:, 0], torch.ones(4), atol=1e-3)
        out, _ = actor(x, torch.Generator().manual_seed(0))
        out[:, 0].sum().backward()
        grads[name] = sum(float(p.grad.abs().sum()) for n, p in actor.named_parameters()
                          if "lora_B" in n and p.grad is not None)
        engine.close()
    assert grads["plain"] == 0.0  # atanh of the clamped action: no adapter can move it
    assert grads["tanh"] > 0.0


def test_the_stored_windows_are_the_ones_the_base_acted_on(tmp_path):
    engine = engine_for(tmp_path, "sac_finetune", arch="rnn", hidden=16, layers=1, history=4, **TANH_BASE)
    method = engine.method
    method.agent = engine.agent
    obs = engine.env.reset()
    out = method.act(obs, EXPLORE, 0)
    assert torch.equal(out.extras["window"], method.base.window().flatten(1))
    step = engine.env.step(out.action[:, 0])
    done = step.done
    nxt = method.after_decision(step.obs, step.final_obs, done)["window_next"]
    method.act(step.obs, EXPLORE, 2)
    assert torch.equal(nxt[~done], method.base.window().flatten(1)[~done])
    assert engine.agent.actor.adapters == ["head"]  # peft has no LSTM adapter: the head alone
    engine.close()


def test_full_fine_tuning_with_rank_0_no_critic_warmup_and_chunked_bases_refused(tmp_path):
    engine = engine_for(tmp_path / "full", "sac_finetune", ["method.lora_rank=0"])
    assert engine.agent.actor.adapters == ["every weight"]
    assert all(p.requires_grad for p in engine.agent.actor.parameters())
    assert engine.sac.critic_warmup == 0  # the paper's baselines do not warm-start the critic
    engine.close()
    with pytest.raises(BenchError, match="diffusion acts in chunks"):
        engine_for(tmp_path / "dp", "sac_finetune", arch="diffusion")
    with pytest.raises(BenchError, match="actor must be base"):
        engine_for(tmp_path / "fresh", "sac_finetune", ["method.actor=fresh"])


def test_a_resumed_fine_tuning_run_ends_where_an_uninterrupted_one_does(tmp_path):
    def make(name):
        return lambda steps: engine_for(tmp_path / name, "sac_finetune", ["method.init_log_std=-2"], steps=steps,
                                        arch="bet", **BET, **TANH_BASE)  # the same seeded tiny base each time
    whole = extended_weights(make("whole"), 1200, 1200)
    assert torch.equal(extended_weights(make("part"), 800, 1200), whole)


def test_a_chunked_base_is_refused_before_any_work_and_skipped_by_all_with_the_reason():
    from bench.sweep import expand
    from bench.training import resolve

    with pytest.raises(BenchError, match="acts in chunks"):
        resolve("adroit/Door", "sac_finetune", "diffusion")  # before any base is trained
    with pytest.raises(BenchError, match="DIPO fine-tunes Diffusion Policy"):
        expand("rlpd,policy_decorator", "adroit/Door", 1, base="diffusion")
    specs, skipped = expand("all", "adroit/Door", 1, base="diffusion")
    assert {s.method for s in specs} >= {"policy_decorator", "residual_rl", "jsrl", "base"}
    assert sorted(name.split()[1] for name, _ in skipped) == ["calql", "fish", "ppo_finetune", "rlpd", "rot",
                                                               "sac_finetune"]
    assert all("acts in chunks" in reason or "backbone=ppo" in reason for _, reason in skipped)
