"""ResFiT (``methods/plugins/resfit.py``) on the shared engine: its run defaults are the official
config's, the untrained residual (zero last layer) leaves the base's actions unchanged on a chunk-1
and on a chunked base, its TD target is the n-step, target-actor, 2-of-10-heads one by hand, its
actor learns every 4th update on the deterministic residual with a Polyak target, the demos carry
the base's actions, and a run killed by kill -9 resumes to the uninterrupted numbers (real Door
env, tiny bases)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from torch import nn

from bench.training import resolve
from methods.method import EVAL, EVAL_BASE, EXPLORE
from tests.faults.test_faults import _bench, _numbers, _writes
from tests.methods.test_dipo import DP
from tests.methods.test_finetune import recorded_evaluation
from tests.methods.test_online import DOOR, TINY, engine_for, tiny_base
from tests.methods.test_rlpd import record_door

ONLINE = ["method.offline_ratio=0"]  # the tests that need no demos


def test_the_run_defaults_are_the_official_configs_and_bench_config_lists_them():
    config = resolve(DOOR, "resfit", "mlp")
    sac, method = config.sac, config.method
    assert (sac.num_critics, sac.target_subset, sac.actor_q) == (10, 2, "mean")
    assert (sac.fixed_std, sac.noise_clip, sac.n_step, sac.gamma) == (0.05, 0.3, 3, 0.99)
    assert (sac.utd, sac.actor_every, sac.critic_warmup, sac.learning_starts) == (4, 4, 10_000, 10_000)
    assert sac.actor_target and not sac.actor_loss_noise and not sac.entropy_backup and sac.critic_layer_norm
    assert (sac.tau, sac.actor_lr, sac.critic_lr, sac.batch_size, sac.buffer_size, sac.max_grad_norm) == (
        0.005, 1e-6, 1e-4, 256, 200_000, 1.0)
    assert (method.action_scale, method.warmup_noise, method.offline_ratio) == (0.1, 0.2, 0.5)
    # the README's launch line is four --set away
    readme = resolve(DOOR, "resfit", "mlp", overrides=["method.action_scale=0.2", "sac.fixed_std=0.025",
                                                        "sac.n_step=5", "sac.gamma=0.995"])
    assert (readme.method.action_scale, readme.sac.fixed_std, readme.sac.n_step, readme.sac.gamma) == (
        0.2, 0.025, 5, 0.995)
    out = subprocess.run([sys.executable, "-m", "bench.cli", "config", DOOR, "--method", "resfit", "--base", "mlp",
                          "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-1500:]
    keys = {row["key"]: row for row in json.loads(out.stdout)["keys"]}
    for key in ("method.action_scale", "method.warmup_noise", "method.offline_ratio", "sac.actor_every",
                "sac.actor_target", "sac.actor_loss_noise"):
        assert keys[key]["help"], key
    assert keys["sac.actor_every"]["value"] == 4 and keys["sac.actor_every"]["default"] == 1


@pytest.mark.parametrize("arch, kwargs", [("mlp", {}), ("diffusion", DP)])
def test_the_untrained_residual_leaves_the_bases_actions_unchanged(tmp_path, arch, kwargs):
    engine = engine_for(tmp_path, "resfit", ONLINE, steps=600, arch=arch, **kwargs)
    method, actor = engine.method, engine.agent.actor
    last = [m for m in actor.net if isinstance(m, nn.Linear)][-1]
    assert not last.weight.any() and not last.bias.any()  # zero-initialised: a zero residual
    # one decision per env step, whatever the base's chunk (the Pen MLP's 1, Diffusion Policy's 4)
    assert method.chunk == 1 and method.base_chunk_len == (4 if arch == "diffusion" else 1)
    noise = method.eval_base.generator.get_state()
    base_metrics, base_actions = recorded_evaluation(engine, EVAL_BASE)
    method.eval_base.generator.set_state(noise)  # the same diffusion noise for the residual's base
    mine_metrics, mine_actions = recorded_evaluation(engine, EVAL)
    assert mine_metrics == base_metrics
    assert torch.equal(mine_actions, base_actions.clamp(-1, 1))  # the env clips the base's actions too
    # in training the executed action is the base's plus the exploration noise alone
    obs = engine.env.reset()
    out = method.act(obs, EXPLORE, 0)
    noise = out.actor_out
    assert torch.equal(out.action[:, 0], (out.extras["base"] + noise).clamp(-1, 1))
    assert 0 < float(noise.abs().max()) < 0.05 * 6 and out.action.shape == (len(obs), 1, method.act_dim)
    engine.close()


def test_the_td_target_is_the_n_step_target_actor_two_random_heads_one_by_hand(tmp_path):
    engine = engine_for(tmp_path, "resfit", ONLINE, steps=600)
    method, agent, gamma = engine.method, engine.agent, engine.sac.gamma
    pushed, push = [], engine.n_step.push

    def recording(rows, next_keys, done):
        pushed.append({key: value.clone() for key, value in rows.items()})
        return push(rows, next_keys, done)

    engine.n_step.push = recording
    engine.obs = engine.env.reset()
    for _ in range(8):  # no Door episode ends in 8 steps
        engine.store_transition(*engine.collect()[:3])
    # env 0's first row: three decisions' rewards summed, bootstrapped from the third's s'
    row = {key: value[0] for key, value in engine.buffer.data.items()}
    first = pushed[0]
    assert torch.equal(row["obs"], first["obs"][0]) and torch.equal(row["base"], first["base"][0])
    assert torch.equal(row["next_obs"], pushed[2]["next_obs"][0]) and torch.equal(row["base_next"],
                                                                                   pushed[2]["base_next"][0])
    reward = sum(gamma ** k * float(pushed[k]["reward"][0]) for k in range(3))
    assert float(row["reward"]) == pytest.approx(reward, abs=1e-6)
    assert torch.allclose(engine.buffer.data["discount"][:len(engine.buffer)], torch.tensor(gamma ** 3))

    with torch.no_grad():  # an actor and a target actor that differ (and a non-zero residual)
        for k, net in enumerate((agent.actor, agent.actor_target)):
            for p in net.parameters():
                p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel() + k)) * 0.3)
    batch = engine.buffer.sample(16, torch.Generator().manual_seed(0))
    y = agent.sac_target(batch, method, agent.entropy_coef, torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        x = torch.cat([batch["next_obs"], batch["base_next"]], -1)
        mean = 0.1 * torch.tanh(agent.actor_target.net(x))
        noise = (torch.randn(mean.shape, generator=g) * 0.05).clamp(-0.3, 0.3)  # TD3's target smoothing
        action = (batch["base_next"] + (mean + noise).clamp(-1, 1)).clamp(-1, 1)
        q = torch.stack([m(torch.cat([batch["next_obs"], action], -1)).squeeze(-1)
                         for m in agent.critic_target.members])
        heads = torch.randperm(10, generator=g)[:2]
        want = batch["reward"] + batch["discount"] * (1 - batch["terminated"]) * q[heads].min(0).values
    assert torch.allclose(y, want, atol=1e-6)  # no entropy term, the target actor's residual
    engine.close()


def test_the_actor_learns_every_fourth_update_on_the_deterministic_residual_and_its_target_follows(tmp_path):
    engine = engine_for(tmp_path, "resfit", [*ONLINE, "sac.critic_warmup=8"], steps=600)
    method, agent = engine.method, engine.agent
    engine.obs = engine.env.reset()
    for _ in range(40):
        engine.store_transition(*engine.collect()[:3])
    flags, update = [], engine._agent_update

    def recording(batch, method, generator, actor):
        flags.append(actor)
        return update(batch, method, generator, actor)

    engine._agent_update = recording
    engine._update_round(16)  # the warm-up holds the actor for whole rounds
    engine._update_round(8)
    assert flags == [False] * 16 + [(u + 1) % 4 == 0 for u in range(16, 24)]

    batch = engine._sample()
    x = torch.cat([batch["obs"], batch["base"]], -1)
    with torch.no_grad():
        for p in agent.actor.parameters():  # a residual that is not zero
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())) * 0.3)
        residual = 0.1 * torch.tanh(agent.actor.net(x))
        q = agent.q(batch["obs"], (batch["base"] + residual).clamp(-1, 1))
        before = [p.clone() for p in agent.actor_target.parameters()]
    losses = agent._actor_update(batch, method, torch.Generator().manual_seed(1), agent.entropy_coef)
    # TD3's actor: minus the ensemble's mean Q of the deterministic residual, no entropy
    assert float(losses["actor_loss"]) == pytest.approx(float(-q.mean(0).mean()), abs=1e-6)
    for old, target, new in zip(before, agent.actor_target.parameters(), agent.actor.parameters()):
        assert torch.allclose(target, old + 0.005 * (new - old), atol=1e-7)
    engine.close()


def test_the_demos_carry_the_bases_actions_and_the_critic_sees_the_demo_actions(tmp_path):
    dataset, _ = record_door()
    engine = engine_for(tmp_path, "resfit", [], steps=600, demos=dataset)
    method, rows, gamma = engine.method, engine.offline.data, engine.sac.gamma
    assert len(engine.offline) == 48 and method.resolved()["demos"]["episodes"] == 3
    # the critic's action of a demo row is the demo's own action
    demo = torch.cat([torch.as_tensor(e.actions[:n], dtype=torch.float32).clamp(-1, 1)
                      for e, n in zip(dataset.episodes, (20, 8, 20))])
    assert torch.allclose(method.critic_action(rows["actor_out"], rows, next_state=False), demo, atol=1e-6)
    # episode 0 (20 steps, truncated): the base acting along it; 3-step rows take s' fields 3 steps on
    episode = dataset.episodes[0]
    states = torch.cat([torch.as_tensor(episode.observations), torch.as_tensor(episode.final_observation)[None]])
    base = method.ctx.make_base(1, 0)
    acted = torch.cat([base.act(s[None]) for s in states])
    for t in range(20):
        m = min(3, 20 - t)
        assert float(rows["discount"][t]) == pytest.approx(gamma ** m)
        assert torch.allclose(rows["base"][t], acted[t]) and torch.allclose(rows["base_next"][t], acted[t + m])
        assert torch.equal(rows["next_obs"][t], states[t + m])
    engine.close()


def test_a_resfit_run_killed_mid_run_resumes_to_the_uninterrupted_numbers(tmp_path):
    from tests.conftest import write_flat_npz

    demos = tmp_path / "door.npz"
    write_flat_npz(demos, 39, 28, [40, 30, 50])
    sets = [arg for item in [*TINY, "sac.critic_warmup=32", "sac.utd=0.5"] for arg in ("--set", item)]
    args = ["train", DOOR, "--method", "resfit", "--base", "mlp", "--base-ckpt", str(tiny_base(tmp_path)),
            "--demos", str(demos), "--steps", "800", *sets]
    clean = _bench(*args, "--out", str(tmp_path / "clean"), fault="count:0")
    assert clean.returncode == 0, clean.stderr[-1500:]
    out = tmp_path / "killed"
    assert _bench(*args, "--out", str(out), fault=f"kill:{_writes(clean.stderr) // 2}").returncode == 137
    again = _bench(*args, "--out", str(out))
    assert again.returncode == 0, again.stderr[-1500:]
    assert (out / "DONE").exists() and _numbers(out) == _numbers(tmp_path / "clean")


def test_the_learner_keeps_every_tensor_on_its_device(tmp_path, monkeypatch):
    """``tests/methods/test_device.py``'s check (the learner on torch's ``meta`` device) on ResFiT,
    its demos, target actor and delayed actor included."""
    from tests.methods import test_device

    monkeypatch.setitem(test_device.CASES, "resfit", ({"overrides": ["sac.critic_warmup=0", "sac.actor_every=1"]},
                                                       True))
    test_device.test_the_learner_keeps_every_tensor_on_its_device("resfit", tmp_path, monkeypatch)
