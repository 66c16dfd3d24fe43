"""The fine-tunable base actor (``methods.finetune``) that sac_finetune, rlpd, calql and rot
share: it starts exactly at the base (a plain head acting past its normalised bounds too, a
dropout base refused), LoRA sits where the paper puts it and alone learns, a saturated base
action still gets a gradient, the stored windows are the ones the base acted on, and runs resume
exactly (real Door env, tiny bases)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from methods.base.frozen import load_model, save_checkpoint
from methods.base.models import get_arch
from methods.method import EVAL, EVAL_BASE, EXPLORE
from tasks.dataset import NormStats
from tasks.errors import BenchError
from tests.conftest import extended_weights
from tests.methods.test_online import DOOR, engine_for, tiny_base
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


def saturated_base(tmp_path, head: str):
    """A tiny MLP base on demo actions in [-0.5, 0.5] whose head puts dims 0-9 at +1.6 and 10-13
    at -1.4 of its normalised units (plain head), or tanh-saturates them (modified head): past
    +-1 there, inside the env's bounds."""
    model_cls, config_cls = get_arch("mlp")
    torch.manual_seed(0)
    model = model_cls(39, 28, config_cls(**(TANH_BASE if head == "modified" else {})))
    with torch.no_grad():
        last = model.net[-1]
        last.weight[:14] *= 0.01
        last.bias[:10], last.bias[10:14] = (5.0, -5.0) if head == "modified" else (1.6, -1.4)
    stats = NormStats(np.zeros(39, np.float32), np.ones(39, np.float32), np.zeros(28, np.float32),
                      np.ones(28, np.float32), np.full(28, -0.5, np.float32), np.full(28, 0.5, np.float32))
    return save_checkpoint(tmp_path / f"{head}.pt", model, stats, DOOR)


@pytest.mark.parametrize("head, method", [("plain", "sac_finetune"), ("plain", "rlpd"), ("plain", "rot"),
                                          ("modified", "sac_finetune")])
def test_the_untrained_actor_is_its_base_where_the_base_acts_past_its_normalised_bounds(tmp_path, head, method):
    dataset, _ = record_door()
    overrides = ["sac.critic_trunk=8"] if method == "rot" else []
    engine = engine_for(tmp_path, method, overrides, steps=600, ckpt=saturated_base(tmp_path, head), demos=dataset)
    with torch.no_grad():
        raw = engine.method.base.model.predict(torch.zeros(1, 1, 39))[0, 0]
    assert (raw[:10] > 1.5).all() if head == "plain" else (raw[:10] > 0.999).all()
    base_metrics, base_actions = recorded_evaluation(engine, EVAL_BASE)
    mine_metrics, mine_actions = recorded_evaluation(engine, EVAL)
    assert mine_metrics == base_metrics
    assert torch.equal(mine_actions, base_actions.clamp(-1, 1))  # step for step, bit for bit
    engine.close()


def test_a_base_acting_with_dropout_is_refused_and_in_eval_mode_it_is_the_actor(tmp_path):
    dataset, _ = record_door()
    kwargs = {**BET, **TANH_BASE}  # BeT's dropout: 0.1
    with pytest.raises(BenchError, match=r"acts with dropout .*--set base_rollout=eval$"):
        engine_for(tmp_path / "asked", "sac_finetune", ["base_rollout=dropout"], arch="bet", **kwargs)
    model, stats, _ = load_model(tiny_base(tmp_path, arch="bet", **kwargs), DOOR)
    prefers = save_checkpoint(tmp_path / "prefers.pt", model, stats, DOOR, rollout_mode="dropout")
    with pytest.raises(BenchError, match="base_rollout=eval"):  # the checkpoint's own mode, unasked
        engine_for(tmp_path / "prefers", "rot", ["sac.critic_trunk=8"], arch="bet", ckpt=prefers, demos=dataset)
    engine = engine_for(tmp_path / "eval", "rot", ["sac.critic_trunk=8", "base_rollout=eval"], steps=600, arch="bet",
                        ckpt=prefers, demos=dataset)
    assert engine.method.eval_base.rollout_mode == "eval"
    base_metrics, base_actions = recorded_evaluation(engine, EVAL_BASE)
    mine_metrics, mine_actions = recorded_evaluation(engine, EVAL)
    assert mine_metrics == base_metrics
    first = engine.eval_env.num_envs * 3  # BeT: floats apart at 1e-6 off torch's fast path (see above)
    assert torch.allclose(mine_actions[:first], base_actions[:first].clamp(-1, 1), rtol=0, atol=1e-5)
    engine.close()
    fresh = engine_for(tmp_path / "fresh", "rlpd", ["base_rollout=dropout", "method.actor=fresh"], arch="bet",
                       ckpt=prefers, demos=dataset)  # a fresh actor is not the base: a dropout base is fine
    assert fresh.method.base.rollout_mode == "dropout"
    fresh.close()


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


def test_a_saturated_base_action_gets_a_gradient_on_either_head(tmp_path):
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
    assert grads["plain"] > 0.0  # the part past the clamp is a shift: it passes the gradient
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


def test_a_sweep_on_a_dropout_base_skips_the_fine_tuners_with_all_and_refuses_them_by_name(tmp_path):
    import subprocess
    import sys

    from bench.sweep import drop_refused_rollouts, expand

    model, stats, _ = load_model(tiny_base(tmp_path, arch="bet", **BET), DOOR)
    prefers = save_checkpoint(tmp_path / "prefers.pt", model, stats, DOOR, rollout_mode="dropout")
    specs, _ = expand("all", DOOR, 1, base="bet")
    kept, skipped = drop_refused_rollouts(specs, {DOOR: str(prefers)}, skip=True)
    fine_tuners = ["calql", "rlpd", "rot", "sac_finetune"]  # ppo_finetune: the SAC backbone's expand left it out
    assert sorted(name.split()[1] for name, _ in skipped) == fine_tuners
    assert all(reason.endswith("--set base_rollout=eval") for _, reason in skipped)
    assert {s.method for s in kept} == {s.method for s in specs} - set(fine_tuners)  # residuals, JSRL, FISH, base
    assert drop_refused_rollouts(specs, {}, skip=True)[1] == []  # a base bench trains acts in eval mode
    asked, _ = expand("all", DOOR, 1, base="bet", overrides=["base_rollout=eval"])
    assert drop_refused_rollouts(asked, {DOOR: str(prefers)}, skip=True)[1] == []
    named, _ = expand("rot,policy_decorator", DOOR, 1, base="bet")
    with pytest.raises(BenchError, match=r"^rot fine-tunes the base as its actor.*--set base_rollout=eval$"):
        drop_refused_rollouts(named, {DOOR: str(prefers)}, skip=False)
    dry = subprocess.run([sys.executable, "-m", "bench.cli", "run", "--methods", "all", "--tasks", DOOR, "--base", "bet",
                          "--seeds", "1", "--base-ckpt", f"{DOOR}={prefers}", "--out", str(tmp_path / "out"),
                          "--dry-run"], capture_output=True, text=True)
    assert dry.returncode == 0, dry.stderr
    assert f"skipped {DOOR} sac_finetune seed 0: sac_finetune fine-tunes the base as its actor" in dry.stderr
    assert "sac_finetune" not in dry.stdout and "policy_decorator" in dry.stdout
