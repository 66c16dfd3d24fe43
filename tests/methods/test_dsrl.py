"""DSRL and DSRL-NA (``methods/plugins/dsrl.py``, ``methods/dsrl.py``) on a Diffusion Policy base: a
given initial noise runs the base's own deterministic DDIM, the chunk DSRL executes for its noise
policy's output w is bit for bit the base's DDIM chunk from initial noise w (training, warm-up and
evaluation), DSRL-NA distils its action critic into the noise critic on the base's own noise at its
ratio, other bases are refused in one line, and runs killed by kill -9 resume to the uninterrupted
numbers (real Door env, tiny bases)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from bench.training import resolve
from methods.base.models import DiffusionConfig, DiffusionPolicy
from methods.method import EVAL, EXPLORE, WARMUP
from tasks.errors import BenchError
from tests.faults.test_faults import _bench, _numbers, _writes
from tests.methods.test_dipo import DP
from tests.methods.test_online import DOOR, TINY, engine_for, tiny_base


def hand_ddim(model: DiffusionPolicy, window: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The base's DDIM written out: from x = noise, each of its timesteps' epsilon and DDIM step."""
    x, cond = noise.clone(), window.flatten(1)
    with torch.no_grad():
        for t in model.sample_scheduler.timesteps:
            x = model.sample_scheduler.step(model.unet(x, t.expand(len(x)), cond), t, x).prev_sample
    return x


def test_a_given_initial_noise_runs_the_bases_own_deterministic_ddim():
    torch.manual_seed(0)
    model = DiffusionPolicy(5, 3, DiffusionConfig(**DP)).eval()
    obs = torch.randn(6, 2, 5)
    sampled = model.sample(obs, torch.Generator().manual_seed(7))
    noise = torch.randn(6, DP["pred_horizon"], 3, generator=torch.Generator().manual_seed(7))
    assert torch.equal(model.sample(obs, noise=noise), sampled)  # the stochastic sampler is DDIM of its noise
    assert torch.equal(model.sample(obs, noise=noise), hand_ddim(model, obs, noise))  # and draws nothing else
    assert torch.equal(model.predict(obs, noise=noise.flatten(1)), sampled[:, model.executed])
    assert not torch.equal(model.sample(obs, noise=noise * 0.5), sampled)  # the noise steers the sequence


def dsrl_engine(path, method, overrides=(), steps=600):
    return engine_for(path, method, overrides, steps=steps, arch="diffusion", **DP)


@pytest.mark.parametrize("name", ["dsrl", "dsrl_na"])
def test_the_executed_chunk_is_the_bases_ddim_chunk_of_the_noise_policys_output(tmp_path, name):
    engine = dsrl_engine(tmp_path, name)
    method = engine.method
    model, norm, actor = method.base.model, method.base.norm, engine.agent.actor
    n, m, horizon = engine.env.num_envs, method.magnitude, DP["pred_horizon"]
    assert method.noise_dim == horizon * method.act_dim and method.chunk == model.config.act_horizon
    assert m == (1.5 if name == "dsrl" else 1.0)
    obs = engine.env.reset()
    with torch.no_grad():  # the noise policy starts at std 1, as DSRL's SB3 actor, not near-deterministic
        lo, hi = engine.sac.log_std_min, engine.sac.log_std_max
        log_std = lo + 0.5 * (hi - lo) * (torch.tanh(actor.log_std(actor.trunk(obs))) + 1)
    assert float(log_std.abs().max()) < 0.1
    for mode in (WARMUP, EXPLORE, EVAL):
        method.base.reset()
        rng = method.generator.get_state()
        out = method.act(obs, mode, 0)
        g = torch.Generator()
        g.set_state(rng)
        with torch.no_grad():  # the noise policy's output, drawn again from the same RNG
            if mode == WARMUP:  # the base's own N(0, I); DSRL-SAC clips it to its bound
                u = torch.randn(n, method.noise_dim, generator=g) / m
                u = u.clamp(-1, 1) if name == "dsrl" else u
            else:
                u = actor(obs, g, deterministic=mode == EVAL)[0]
        if name == "dsrl":
            assert torch.equal(out.actor_out, u)  # DSRL-SAC stores the noise; DSRL-NA the chunk
        else:
            assert torch.equal(out.actor_out, out.action.flatten(1))
        window = method.base.window()
        want = norm.unaction(hand_ddim(model, window, (m * u).view(n, horizon, -1))[:, model.executed])
        assert torch.equal(out.action, want), mode
    # evaluation: each chunk from the deterministic noise at the evaluation base's window
    method.reset_eval(torch.ones(engine.eval_env.num_envs, dtype=torch.bool))
    obs = engine.eval_env.reset()
    first = method.eval_act(obs, EVAL)
    with torch.no_grad():
        u = actor(obs, deterministic=True)[0]
    want = norm.unaction(hand_ddim(model, method.eval_base.window(), (m * u).view(len(obs), horizon, -1)))
    assert torch.equal(first, want[:, model.executed][:, 0])
    engine.close()


def test_dsrl_na_distils_the_action_critic_into_the_noise_critic_on_the_bases_noise(tmp_path):
    engine = dsrl_engine(tmp_path, "dsrl_na")
    method, agent = engine.method, engine.agent
    engine.obs = engine.env.reset()
    for _ in range(6):
        engine.store_transition(*engine.collect()[:3])
    calls, distill = [], agent.distill

    def counting(batch, method, generator):
        calls.append(1)
        return distill(batch, method, generator)

    agent.distill = counting
    for _ in range(4):
        losses = agent.update(engine._sample(), method, engine.generator)
    assert len(calls) == 2 and agent.updates == 4 and agent.state_dict()["_extra_state"] == {"updates": 4}  # distill_ratio 0.5: DSRL's 10 per 20
    assert set(losses) >= {"critic_loss", "noise_critic_loss", "actor_loss", "entropy_coef"}
    # one step by hand: w ~ N(0, I), a = the base's DDIM chunk from w, each head on Q^A's head
    batch = engine._sample()
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        w = torch.randn(len(batch["obs"]), method.noise_dim, generator=torch.Generator().manual_seed(5))
        history = batch["window"].view(len(w), -1, method.obs_dim)
        chunk = method.base.norm.unaction(hand_ddim(method.base.model, history, w.view(len(w), DP["pred_horizon"], -1))
                                          [:, method.base.model.executed]).flatten(1)
        target = agent.critic(torch.cat([batch["obs"], chunk], -1))
        q_noise = agent.noise_critic(torch.cat([batch["obs"], w / method.magnitude], -1))
    want = ((q_noise - target) ** 2).mean(1).sum()
    assert float(distill(batch, method, g)) == pytest.approx(float(want), rel=1e-5)
    engine.close()


@pytest.mark.parametrize("name", ["dsrl", "dsrl_na"])
def test_other_bases_are_refused_in_one_line_before_any_work(tmp_path, name):
    from bench.sweep import expand

    with pytest.raises(BenchError, match=r"steers a Diffusion Policy's initial DDIM noise \(--base diffusion\)"):
        resolve(DOOR, name, "mlp")
    out = subprocess.run([sys.executable, "-m", "bench.cli", "train", DOOR, "--method", name, "--base", "mlp",
                          "--steps", "100", "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "Traceback" not in out.stderr
    assert out.stderr.startswith("bench: error:") and "--base diffusion" in out.stderr
    assert not (tmp_path / "run").exists()
    specs, skipped = expand("all", DOOR, 1, base="mlp")
    assert name not in {s.method for s in specs} and any(n.endswith(f" {name}") for n, _ in skipped)
    assert name in {s.method for s in expand("all", DOOR, 1, base="diffusion")[0]}


def test_the_run_defaults_are_the_official_configs_and_bench_config_lists_them():
    sac = resolve(DOOR, "dsrl", "diffusion").sac
    assert (sac.gamma, sac.tau, sac.batch_size, sac.actor_lr, sac.critic_lr, sac.utd) == (0.99, 0.005, 256, 3e-4,
                                                                                           3e-4, 5)
    assert (sac.learning_starts, sac.target_entropy, sac.init_entropy_coef, sac.num_critics) == (6004, 0.0, 1.0, 2)
    assert sac.critic_layer_norm and sac.entropy_backup
    na = resolve(DOOR, "dsrl_na", "diffusion")
    assert (na.method.action_magnitude, na.method.distill_ratio) == (1.0, 0.5)
    out = subprocess.run([sys.executable, "-m", "bench.cli", "config", DOOR, "--method", "dsrl_na", "--base",
                          "diffusion", "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-1500:]
    keys = {row["key"]: row for row in json.loads(out.stdout)["keys"]}
    assert keys["method.action_magnitude"]["help"] and keys["method.distill_ratio"]["value"] == 0.5


@pytest.mark.parametrize("name", ["dsrl", "dsrl_na"])
def test_a_run_killed_mid_run_resumes_to_the_uninterrupted_numbers(tmp_path, name):
    sets = [arg for item in [*TINY, "sac.learning_starts=40", "sac.utd=1"] for arg in ("--set", item)]
    args = ["train", DOOR, "--method", name, "--base", "diffusion", "--base-ckpt",
            str(tiny_base(tmp_path, DOOR, "diffusion", **DP)), "--steps", "800", *sets]
    clean = _bench(*args, "--out", str(tmp_path / "clean"), fault="count:0")
    assert clean.returncode == 0, clean.stderr[-1500:]
    out = tmp_path / "killed"
    assert _bench(*args, "--out", str(out), fault=f"kill:{_writes(clean.stderr) // 2}").returncode == 137
    again = _bench(*args, "--out", str(out))
    assert again.returncode == 0, again.stderr[-1500:]
    assert (out / "DONE").exists() and _numbers(out) == _numbers(tmp_path / "clean")


@pytest.mark.parametrize("name", ["dsrl", "dsrl_na"])
def test_the_learner_keeps_every_tensor_on_its_device(name, tmp_path, monkeypatch):
    """``tests/methods/test_device.py``'s check (the learner on torch's ``meta`` device) on DSRL."""
    from tests.methods import test_device

    monkeypatch.setitem(test_device.CASES, name, ({"arch": "diffusion", **DP}, False))
    test_device.test_the_learner_keeps_every_tensor_on_its_device(name, tmp_path, monkeypatch)
