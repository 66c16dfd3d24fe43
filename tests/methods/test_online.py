"""The online engine and its methods, on short real runs (real Adroit Door, real StackCube)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.rundir import RunFiles
from bench.training import build_engine, load_base, resolve
from methods.base.frozen import FrozenPolicy, save_checkpoint
from methods.base.models import get_arch
from methods.method import EVAL, EXPLORE, WARMUP
from tasks.dataset import NormStats
from tasks.errors import BenchError
from tasks.registry import get_task

DOOR = "adroit/Door"
TINY = ["sac.hidden=[32,32]", "sac.batch_size=64", "sac.learning_starts=200", "sac.training_freq=16",
        "engine.num_envs=2", "engine.eval_envs=2", "engine.eval_episodes=2", "engine.eval_every=600",
        "engine.checkpoint_every=400", "engine.log_every=200", "engine.threads=1"]


def tiny_base(tmp_path: Path, task: str = DOOR, arch: str = "mlp", seed: int = 0, **model_kwargs) -> Path:
    """An untrained base checkpoint (identity normalisation) for ``task``."""
    spec = get_task(task)
    model_cls, config_cls = get_arch(arch)
    torch.manual_seed(seed)
    model = model_cls(spec.obs_dim, spec.act_dim, config_cls(**model_kwargs))
    o, a = spec.obs_dim, spec.act_dim
    stats = NormStats(np.zeros(o, np.float32), np.ones(o, np.float32), np.zeros(a, np.float32),
                      np.ones(a, np.float32), -np.ones(a, np.float32), np.ones(a, np.float32))
    return save_checkpoint(tmp_path / f"{arch}.pt", model, stats, spec.id)


def engine_for(tmp_path, method, overrides=(), steps=1200, task=DOOR, arch="mlp", ckpt=None, demos=None,
               **model_kwargs):
    """A tiny engine on ``tmp_path``; ``demos``: the dataset methods that learn from demos get."""
    config = resolve(task, method, arch, seed=0, steps=steps, overrides=[*TINY, *overrides])
    make_base, chunk = None, 1
    if config.base:
        make_base, chunk, _ = load_base(get_task(task), arch, ckpt or tiny_base(tmp_path, task, arch, **model_kwargs),
                                        config.base_rollout)
    return build_engine(config, RunFiles(tmp_path / "run"), make_base, chunk, progress=False,
                        demos=None if demos is None else lambda num: demos)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_schedule_probability_follows_t_over_H(tmp_path):
    engine = engine_for(tmp_path, "policy_decorator", ["method.H=1000", "engine.num_envs=2"])
    method = engine.method
    method.agent = engine.agent
    obs = engine.env.reset()
    for t, expected in [(0, 0.0), (250, 0.25), (500, 0.5), (1000, 1.0), (5000, 1.0)]:
        used = []
        for _ in range(600):
            method._next_base = torch.zeros(2, 28)  # the base action is irrelevant to the mask
            out = method.act(obs, EXPLORE, t)
            used.append((out.actor_out != 0).any(1).float())
        assert abs(torch.cat(used).mean().item() - expected) < 0.05, t
    engine.close()


@pytest.mark.parametrize("critic_input", ["sum", "concat", "res"])
def test_alpha_bounds_residuals_and_critic_sees_documented_action(tmp_path, critic_input):
    alpha = 0.05
    engine = engine_for(tmp_path, "policy_decorator", [f"method.alpha={alpha}", "method.H=400",
                                                        f"method.critic_input={critic_input}"])
    seen, mapped_out = [], []
    q, critic_action = engine.agent.q, engine.method.critic_action

    def spy_q(obs, action, target=False, frozen=False):
        seen.append(action)
        return q(obs, action, target=target, frozen=frozen)

    def spy_map(actor_out, batch, next_state):
        out = critic_action(actor_out, batch, next_state)
        mapped_out.append(out)
        return out

    engine.agent.q, engine.method.critic_action = spy_q, spy_map
    engine.run()
    buf = {k: v[:len(engine.buffer)] for k, v in engine.buffer.data.items()}
    res = buf["actor_out"]
    assert (res != 0).any()
    # executed = base + alpha * res: the mask zeroes whole residuals, never scales them
    obs = engine.env.reset()
    for mode in (WARMUP, EXPLORE, EVAL):
        out = engine.method.act(obs, mode, 10_000)
        assert ((out.action[:, 0] - out.extras["base"]).abs() <= alpha + 1e-6).all()
    batch = engine.buffer.sample(8, torch.Generator().manual_seed(0))
    mapped = critic_action(batch["actor_out"], batch, next_state=False)
    want = {"sum": batch["base"] + alpha * batch["actor_out"],
            "concat": torch.cat([batch["actor_out"], batch["base"]], -1), "res": batch["actor_out"]}[critic_input]
    assert seen and all(any(a is m for m in mapped_out) for a in seen), "every critic call gets the mapped action"
    assert torch.allclose(mapped, want)
    engine.close()


def test_masked_steps_store_zero_residual_and_base_next_is_the_collected_one(tmp_path):
    ckpt = tiny_base(tmp_path)
    engine = engine_for(tmp_path, "policy_decorator", ["method.H=4000"], ckpt=ckpt)
    engine.run()
    n = len(engine.buffer)
    buf = {k: v[:n] for k, v in engine.buffer.data.items()}
    zero = (buf["actor_out"] == 0).all(1)
    assert zero.any() and (~zero).any()
    # the MLP base sees only the current obs: its action at s' can be recomputed exactly
    make_base, _, _ = load_base(get_task(DOOR), "mlp", ckpt)
    fresh = make_base(n, 0)
    assert torch.allclose(fresh.act(buf["next_obs"]), buf["base_next"], atol=1e-5)
    fresh.reset()
    assert torch.allclose(fresh.act(buf["obs"]), buf["base"], atol=1e-5)
    # consecutive decisions of one env: base_next(t) is exactly the base(t+1) that acted
    rows = buf["obs"].view(-1, 2, buf["obs"].shape[1])
    nxt = buf["next_obs"].view_as(rows)
    cont = (rows[1:] == nxt[:-1]).all(-1)
    base = buf["base"].view(-1, 2, 28)
    assert cont.float().mean() > 0.9
    assert torch.equal(buf["base_next"].view(-1, 2, 28)[:-1][cont], base[1:][cont])
    engine.close()


def test_evaluation_is_deterministic_for_a_seed(tmp_path):
    engine = engine_for(tmp_path, "policy_decorator", ["method.H=0"])
    engine.obs = engine.env.reset()
    for _ in range(300):
        transition, next_keys, done, _ = engine.collect()
        engine.store_transition(transition, next_keys, done)
        engine.update()
    first, second = engine.evaluate(EVAL, 3), engine.evaluate(EVAL, 3)
    assert [e.as_dict() for e in first.episodes] == [e.as_dict() for e in second.episodes]
    engine.close()


def _comparable(run_dir):
    evals = [{k: v for k, v in r.items() if k != "wall_time"} for r in read_csv(run_dir / "eval.csv")]
    train = [r for r in read_csv(run_dir / "train.csv")
             if not (r["key"] == "sps" or r["key"].endswith("_seconds"))]
    return evals, [{k: v for k, v in r.items() if k != "wall_time"} for r in train]


def _logged_step(run_dir) -> int:
    """The last env step the run has logged (0 before its first log row)."""
    try:
        rows = read_csv(run_dir / "train.csv")
    except (OSError, csv.Error):
        return 0
    return int(rows[-1]["env_step"]) if rows else 0


def _bench(*args):
    return [sys.executable, "-m", "bench.cli", *args]


def test_kill_9_and_restart_gives_the_uninterrupted_metrics(tmp_path):
    ckpt = tiny_base(tmp_path)
    common = ["train", DOOR, "--method", "policy_decorator", "--base", "mlp", "--base-ckpt", str(ckpt),
              "--steps", "2400", "--set", "method.H=1000", *[x for o in TINY for x in ("--set", o)], "--json"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    whole = tmp_path / "whole"
    subprocess.run(_bench(*common, "--out", str(whole)), check=True, env=env, capture_output=True)
    cut = tmp_path / "cut"
    proc = subprocess.Popen(_bench(*common, "--out", str(cut)), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while _logged_step(cut) <= 1000 and time.time() < deadline:  # past the first checkpoints (400, 800)
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (cut / "DONE").exists(), "killed before it finished"
    out = subprocess.run(_bench(*common, "--out", str(cut)), check=True, env=env, capture_output=True, text=True)
    summary = json.loads(out.stdout)
    assert summary["status"] == "done" and summary["env_steps"] >= 2400
    assert json.loads((cut / "run.json").read_text())["resumes"] == 1
    assert _comparable(cut) == _comparable(whole)
    steps = [int(r["env_step"]) for r in read_csv(cut / "eval.csv")]
    assert steps == [0, 600, 1200, 1800, 2400]
    again = subprocess.run(_bench(*common, "--out", str(cut)), check=True, env=env, capture_output=True, text=True)
    assert json.loads(again.stdout)["skipped"] is True
    # SIGTERM (SLURM's requeue and preemption, the local pool stopping) is recorded, then resumed
    term = tmp_path / "term"
    proc = subprocess.Popen(_bench(*common, "--out", str(term)), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    while not (term / "checkpoints" / "last.pt").exists() and time.time() < deadline + 120:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait() == 143
    assert json.loads((term / "run.json").read_text())["status"] == "interrupted"
    subprocess.run(_bench(*common, "--out", str(term)), check=True, env=env, capture_output=True)
    assert _comparable(term) == _comparable(whole)


def test_residual_rl_jsrl_and_base_run(tmp_path):
    engine = engine_for(tmp_path / "r", "residual_rl")
    assert engine.method.alpha == 1.0 and engine.method.schedule(0) == 1.0
    engine.run()
    engine.close()

    engine = engine_for(tmp_path / "j", "jsrl", ["method.step=50", "method.h0_episodes=3"])
    engine.run()
    rows = read_csv(tmp_path / "j" / "run" / "eval.csv")
    assert rows[0]["policy"] == "base" and rows[1]["policy"] == "learned"
    assert int(rows[0]["jsrl_h"]) == 300  # no successful base episode: h0 is the horizon
    assert rows[1]["jsrl_combined_success"] != "" and int(rows[1]["jsrl_combined_h"]) == 300
    # guided decisions execute the base's action
    m = engine.method
    m.t[:] = 0
    obs = engine.env.reset()
    m.base.reset()
    out = m.act(obs, EXPLORE, 0)
    probe = FrozenPolicy(m.base.model, m.base.norm.stats, 2)
    assert torch.allclose(out.action[:, 0], probe.act(obs), atol=1e-6)
    engine.close()

    engine = engine_for(tmp_path / "b", "base")
    summary = engine.run()
    rows = read_csv(tmp_path / "b" / "run" / "eval.csv")
    assert [int(r["env_step"]) for r in rows] == [0, 600, 1200]
    assert len({r["success_once"] for r in rows}) == 1 and summary["updates"] == 0
    engine.close()


def test_chunked_base_on_stackcube(tmp_path):
    engine = engine_for(tmp_path, "policy_decorator", ["method.H=100", "sac.learning_starts=40"], steps=240,
                        task="maniskill/StackCube", arch="diffusion", down_dims=(8, 16), step_embed=8, groups=4)
    assert engine.method.chunk == 4 and engine.method.actor_out_dim == 16
    summary = engine.run()
    assert summary["env_steps"] >= 240
    assert engine.count.decisions * 4 >= engine.count.env_steps > engine.count.decisions  # env steps count simulator steps
    assert engine.buffer.data["base_next"].shape[1] == 16
    engine.close()


def test_divergence_stops_the_run_as_failed(tmp_path):
    plugin = tmp_path / "nan_method.py"
    plugin.write_text(
        "from methods.method import register_method\n"
        "from methods.plugins.sac import SAC\n"
        "@register_method\n"
        "class Exploding(SAC):\n"
        "    name = 'test_exploding'\n"
        "    def critic_loss_extra(self, agent, batch, generator):\n"
        "        return float('nan')\n")
    out = subprocess.run(_bench("train", DOOR, "--method", "test_exploding", "--plugin", str(plugin),
                                "--steps", "600", *[x for o in TINY for x in ("--set", o)],
                                "--out", str(tmp_path / "run"), "--json"), capture_output=True, text=True)
    assert out.returncode == 1
    summary = json.loads(out.stdout)
    assert summary["status"] == "failed" and "non-finite loss" in summary["error"]
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["status"] == "failed" and "non-finite" in info["error"]
    assert not (tmp_path / "run" / "DONE").exists()


def test_a_plugin_file_registers_a_method_that_runs(tmp_path):
    plugin = tmp_path / "my_method.py"
    plugin.write_text(
        "from dataclasses import dataclass\n"
        "from methods.method import register_method\n"
        "from methods.plugins.policy_decorator import PolicyDecorator, DecoratorConfig\n"
        "@register_method\n"
        "class Halved(PolicyDecorator):\n"
        "    name = 'test_halved'\n"
        "    def __init__(self, cfg, ctx):\n"
        "        super().__init__(cfg, ctx)\n"
        "        self.alpha = self.alpha / 2\n")
    ckpt = tiny_base(tmp_path)
    out = subprocess.run(_bench("train", DOOR, "--method", "test_halved", "--plugin", str(plugin), "--base", "mlp",
                                "--base-ckpt", str(ckpt), "--steps", "600", *[x for o in TINY for x in ("--set", o)],
                                "--out", str(tmp_path / "run"), "--json"), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["status"] == "done" and summary["env_steps"] >= 600
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["method_resolved"]["alpha"] == 0.15  # Door's paper alpha 0.3, halved
    assert info["provenance"]["packages"]["torch"] and "git_commit" in info["provenance"]
    listed = subprocess.run(_bench("list", "methods", "--plugin", str(plugin), "--json"), capture_output=True, text=True)
    names = [m["name"] for m in json.loads(listed.stdout)["methods"]]
    assert {"test_halved", "policy_decorator", "residual_rl", "jsrl", "base", "sac"} <= set(names)


@pytest.mark.parametrize("bad, message", [
    (["--set", "method.alpha=0"], "alpha must be > 0"),
    (["--set", "method.H=-5"], "H must be >= 0"),
    (["--set", "method.alpah=0.1"], "did you mean 'method.alpha'"),
    (["--set", "sac.batch_size=big"], "expected int"),
    (["--method", "policy_decoratr"], "did you mean 'policy_decorator'"),
    (["--base", "gpt"], "unknown base 'gpt'"),
])
def test_bad_input_fails_in_one_line_before_any_work(tmp_path, bad, message):
    args = ["train", DOOR, "--method", "policy_decorator", "--out", str(tmp_path / "run")]
    if bad[0] == "--method":
        args[3] = bad[1]
        bad = []
    out = subprocess.run(_bench(*args, *bad), capture_output=True, text=True)
    assert out.returncode == 2
    assert message in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert not (tmp_path / "run").exists()


def test_tensorboard_gets_the_same_metrics_as_the_csvs(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from bench.training import train_online

    run = tmp_path / "run"
    train_online(DOOR, "policy_decorator", "mlp", steps=600, overrides=[*TINY, "engine.tensorboard=true"], out=run,
                 base_checkpoint=tiny_base(tmp_path), progress=False)
    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    logged = [(e.step, e.value) for e in events.Scalars("eval/success_once")]
    assert logged == [(int(r["env_step"]), pytest.approx(float(r["success_once"]))) for r in read_csv(run / "eval.csv")]
    assert "train/critic_loss" in events.Tags()["scalars"]


def test_the_readme_method_example_runs_with_its_ablation(tmp_path):
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    section = readme[readme.index("### Adding a method"):]
    code = section[section.index("```python\n") + 10:]
    plugin = tmp_path / "smooth_decorator.py"
    plugin.write_text(code[:code.index("```")])
    example = (Path(__file__).parents[2] / "examples" / "smooth_decorator.py").read_text()
    assert example.split("\n", 1)[1] == plugin.read_text().split("\n", 1)[1], "examples/ holds the README's code"
    listed = subprocess.run(_bench("config", DOOR, "--method", "smooth_decorator", "--plugin", str(plugin),
                                   "--json"), capture_output=True, text=True)
    keys = {k["key"]: k for k in json.loads(listed.stdout)["keys"]}
    assert keys["method.smoothness"]["default"] == 1.0 and "from s to s'" in keys["method.smoothness"]["help"]
    assert "bound of the residual" in keys["method.alpha"]["help"]  # the parent's options and help too
    bad = subprocess.run(_bench("train", DOOR, "--method", "smooth_decorator", "--plugin", str(plugin),
                                "--set", "method.smoothness=-1"), capture_output=True, text=True)
    assert bad.returncode == 2 and "smoothness must be >= 0" in bad.stderr
    out = subprocess.run(_bench("train", DOOR, "--method", "smooth_decorator", "--plugin", str(plugin),
                                "--base", "mlp", "--base-ckpt", str(tiny_base(tmp_path)), "--steps", "600",
                                "--set", "method.smoothness=1000", *[x for o in TINY for x in ("--set", o)],
                                "--out", str(tmp_path / "run"), "--json"), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["plugins"][0]["path"] == str(plugin.resolve()) and len(info["plugins"][0]["sha256"]) == 64
    smoothed = [r["value"] for r in read_csv(tmp_path / "run" / "train.csv") if r["key"] == "actor_loss"]
    # without its --plugin, the run says which file it needs
    again = subprocess.run(_bench("train", DOOR, "--method", "smooth_decorator", "--out", str(tmp_path / "run")),
                           capture_output=True, text=True)
    assert again.returncode == 2 and f"--plugin {plugin.resolve()}" in again.stderr
    from bench.sweep import expand
    from methods.method import load_plugin

    load_plugin(plugin)
    specs, _ = expand("smooth_decorator", DOOR, 1, ablation="smoothness", base="mlp")
    assert [s.variant for s in specs] == ["mlp-smoothness=0.1", "mlp-smoothness=1.0", "mlp-smoothness=10.0"]
    plain = subprocess.run(_bench("train", DOOR, "--method", "policy_decorator", "--base", "mlp", "--base-ckpt",
                                  str(tiny_base(tmp_path)), "--steps", "600", *[x for o in TINY for x in ("--set", o)],
                                  "--out", str(tmp_path / "plain"), "--json"), capture_output=True, text=True)
    assert plain.returncode == 0
    plain_loss = [r["value"] for r in read_csv(tmp_path / "plain" / "train.csv") if r["key"] == "actor_loss"]
    assert smoothed and smoothed != plain_loss  # its actor loss is the one trained


def test_the_base_can_act_with_dropout_on_as_the_official_code(tmp_path):
    engine = engine_for(tmp_path, "policy_decorator", ["base_rollout=dropout"], arch="bet")
    assert engine.method.base.rollout_mode == "dropout" and engine.method.eval_base.stochastic
    _, _, info = load_base(get_task(DOOR), "bet", tiny_base(tmp_path, arch="bet"), "dropout")
    assert info["rollout_mode"] == "dropout"  # recorded in run.json's base_policy
    engine.close()
    plain = engine_for(tmp_path / "plain", "policy_decorator", [], arch="bet")
    assert plain.method.base.rollout_mode == "eval" and not plain.method.eval_base.stochastic
    plain.close()
    with pytest.raises(BenchError, match="expected eval or dropout"):
        resolve(DOOR, "policy_decorator", "bet", overrides=["base_rollout=drop"])


def test_alpha_from_the_demonstrations_action_scale(tmp_path):
    engine = engine_for(tmp_path, "policy_decorator", ["method.alpha_from_demos=true"])
    assert engine.method.resolved()["alpha"] == pytest.approx(1.0)  # tiny_base's stats: unit action std
    engine.close()
    paper = engine_for(tmp_path / "p", "policy_decorator", [])
    assert paper.method.resolved()["alpha"] == 0.3  # Door's paper value
    paper.close()


def test_critic_warmup_holds_the_actor_for_its_updates(tmp_path):
    """sac.critic_warmup=N: the first N updates step the critics only (logged actor loss 0; the
    first log row comes after 52 updates), later ones the actor too."""
    from bench.training import train_online

    run = tmp_path / "run"
    train_online(DOOR, "policy_decorator", "mlp", steps=1200, overrides=[*TINY, "sac.critic_warmup=60"], out=run,
                 base_checkpoint=tiny_base(tmp_path), progress=False)
    rows = [r for r in read_csv(run / "train.csv") if r["key"] in ("actor_loss", "critic_loss", "updates")]
    by_step: dict[int, dict[str, float]] = {}
    for r in rows:
        by_step.setdefault(int(r["env_step"]), {})[r["key"]] = float(r["value"])
    trained = [v for _, v in sorted(by_step.items()) if v.get("updates", 0) > 0 and "actor_loss" in v]
    assert trained[0]["actor_loss"] == 0.0 and trained[0]["critic_loss"] > 0, trained[0]
    assert trained[-1]["actor_loss"] != 0.0, trained[-1]


def test_mean_penalty_adds_the_squared_deterministic_residual_to_the_actor_loss(tmp_path):
    engine = engine_for(tmp_path, "policy_decorator", ["method.mean_penalty=3", "engine.total_steps=400"])
    engine.run()
    batch, agent = engine.buffer.sample(16, torch.Generator().manual_seed(0)), engine.agent
    default = torch.tensor(0.5)
    with torch.no_grad():
        mean = agent.actor(engine.method.actor_input(batch["obs"], batch, False), deterministic=True)[0]  # tanh'd
        loss = engine.method.actor_loss(agent, batch, default, None)
    assert float(mean.abs().max()) > 0
    assert float(loss) - 0.5 == pytest.approx(3 * float(mean.pow(2).mean()), rel=1e-3)
    engine.close()
    fading = engine_for(tmp_path / "fade", "policy_decorator",
                        ["method.mean_penalty=3", "method.mean_penalty_fade=True", "method.H=1000"])
    for eps, weight in ((0.0, 3.0), (0.25, 2.25), (1.0, 0.0)):  # the weight follows 1 - the schedule
        fading.method.eps = eps
        with torch.no_grad():
            loss = fading.method.actor_loss(agent, batch, default, None)
        assert float(loss) - 0.5 == pytest.approx(weight * float(mean.pow(2).mean()), rel=1e-3, abs=1e-7)
    fading.close()
    plain = engine_for(tmp_path / "plain", "policy_decorator", ["engine.total_steps=400"])
    assert plain.method.actor_loss(agent, batch, default, None) is default  # 0: the paper's loss
    plain.close()


def test_engine_threads_fix_the_initial_weights_whatever_the_process_started_with(tmp_path):
    """engine.threads is applied before any network exists: MKL's QR (orthogonal init) gives other
    floats with 2 threads than with 1, which made runs depend on the executor's thread share."""
    wide = ["sac.hidden=[256,256,256]", "engine.threads=1"]
    weights = []
    before = torch.get_num_threads()
    try:
        for threads in (2, 1):
            torch.set_num_threads(threads)
            engine = engine_for(tmp_path / str(threads), "policy_decorator", wide)
            weights.append(torch.cat([p.detach().flatten() for p in engine.agent.actor.parameters()]))
            engine.close()
    finally:
        torch.set_num_threads(before)
    assert torch.equal(weights[0], weights[1])


def test_n_step_returns_fill_the_buffer_and_resume_exactly(tmp_path):
    """sac.n_step=3: every stored row carries gamma^m for m <= 3 decisions, and a run extended from
    its final checkpoint at 800 steps ends where an uninterrupted one does (nothing is pending at a
    cut)."""
    opts = ["sac.n_step=3", "method.H=0"]
    whole = engine_for(tmp_path / "whole", "policy_decorator", opts, steps=1200)
    whole.run()
    weights = torch.cat([p.flatten() for p in whole.agent.parameters()])
    gamma = whole.sac.gamma
    discount = whole.buffer.data["discount"][:len(whole.buffer)]
    powers = torch.tensor([gamma, gamma ** 2, gamma ** 3])
    assert torch.isclose(discount[:, None], powers).any(1).all()
    assert (torch.isclose(discount, powers[2])).float().mean() > 0.5  # most rows span 3 decisions
    assert len(whole.buffer) == whole.count.decisions  # every decision stored exactly once
    whole.close()
    part = engine_for(tmp_path / "part", "policy_decorator", opts, steps=800)
    part.run()
    part.close()
    resumed = engine_for(tmp_path / "part", "policy_decorator", opts, steps=1200)
    resumed.run()
    resumed.close()
    assert torch.equal(torch.cat([p.flatten() for p in resumed.agent.parameters()]), weights)
    (evals, train), (whole_evals, whole_train) = _comparable(tmp_path / "part" / "run"), _comparable(tmp_path / "whole" / "run")
    assert [r for r in evals if r["env_step"] != "800"] == whole_evals and train == whole_train  # 800: the first budget's end


def test_the_residual_example_written_from_residual_method_runs_and_gates_its_residual(tmp_path):
    from methods.method import load_plugin

    load_plugin(Path(__file__).parents[2] / "examples" / "gated_residual.py")
    stored = {}
    for threshold in ("1e9", "0"):  # the gate never opens after the warm-up / always does
        engine = engine_for(tmp_path / threshold, "gated_residual", [f"method.threshold={threshold}"], steps=600)
        engine.run()
        n, starts = len(engine.buffer), engine.sac.learning_starts  # buffer rows: decisions summed over envs
        assert n == engine.count.decisions
        out = engine.buffer.data["actor_out"][:n]
        assert out[:starts].abs().min() > 0  # uniform residuals everywhere while warming up
        stored[threshold] = out[starts:].abs().sum()
        engine.close()
    assert stored["1e9"] == 0 and stored["0"] > 0
