"""Image bases and Policy Decorator on pixels (real Adroit Pen frames, tiny budgets)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from bench.bases import train_base
from bench.probe import probe_base
from bench.sweep import expand
from bench.training import load_base, resolve
from methods.base.frozen import load_frozen_policy, load_model
from methods.base.train import default_config
from methods.base.vision import ImageEncoder, VisionConfig, VisualPolicy, random_shift
from tasks.errors import BenchError
from tasks.image_demos import image_demos, load_images
from tasks.registry import get_task
from tests.methods.test_online import _bench, _comparable, _logged_step
from tests.tasks.test_image_obs import _record

PEN = "adroit/Pen"


def test_random_shift_crops_each_image_from_its_padded_copy_at_its_own_offset():
    images = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).view(2, 3, 8, 8)
    shifted = random_shift(images, 2, torch.Generator().manual_seed(0))
    padded = torch.nn.functional.pad(images, (2, 2, 2, 2), mode="replicate")
    dy, dx = torch.randint(0, 5, (2, 2, 1), generator=torch.Generator().manual_seed(0))
    for b in range(2):
        y, x = int(dy[b]), int(dx[b])
        assert torch.equal(shifted[b], padded[b, :, y:y + 8, x:x + 8])
    assert not torch.equal(shifted[0], images[0]) or not torch.equal(shifted[1], images[1])


def test_the_encoder_sees_the_hand_joints_beside_the_image_and_pools_frames():
    encoder = ImageEncoder(VisionConfig(features=8, pool=2), state_dim=45, proprio_dim=24).eval()
    states, frames = torch.randn(3, 45), torch.randint(0, 256, (3, 128, 128, 3), dtype=torch.uint8)
    out = encoder(states, frames)
    assert out.shape == (3, 8 + 24) and encoder.out_dim == 32
    assert torch.allclose(out[:, 8:], states[:, :24])  # z-scored with identity statistics
    moved = states.clone()
    moved[:, 24:] += 10  # the object and goal entries: seen only through the image
    assert torch.equal(encoder(moved, frames), out)
    with pytest.raises(BenchError, match="vision.state=proprio"):
        ImageEncoder(VisionConfig(), state_dim=10, proprio_dim=None)
    two = ImageEncoder(VisionConfig(encoder="resnet18", features=8, state="none"), 45, 24, cameras=2).eval()
    pair = torch.randint(0, 256, (2, 64, 128, 3), dtype=torch.uint8)  # ManiSkill's two cameras side by side
    assert two(torch.zeros(2, 45), pair).shape == (2, 8) and two.cnn.net[0].in_channels == 6
    swapped = torch.cat([pair[:, :, 64:], pair[:, :, :64]], dim=2)
    assert not torch.allclose(two(torch.zeros(2, 45), swapped), two(torch.zeros(2, 45), pair))


@pytest.fixture(scope="module")
def visual_base(tmp_path_factory):
    """A Diffusion Policy image base trained for a few steps on two re-rendered Pen demos."""
    tmp = tmp_path_factory.mktemp("visual")
    dataset = load_images(image_demos(PEN, _record(tmp / "pen.npz", seeds=(10, 12)), range(5, 20), tmp / "cache"))
    config = default_config("diffusion", "adroit", "quick", obs_mode="rgb")
    config = replace(config, vision=replace(config.vision, features=16),
                     optim=replace(config.optim, steps=200, batch_size=8, warmup=5),
                     eval=replace(config.eval, every=200, episodes=1, final_episodes=1, envs=1),
                     model=replace(config.model, down_dims=(16, 32), step_embed=16))
    return train_base(get_task(PEN), dataset, config, tmp / "store", progress=False)


def test_a_tiny_visual_diffusion_base_trains_and_reloads_as_its_encoder_and_policy(visual_base):
    losses = [row["loss"] for row in _csv_rows(visual_base.run_dir / "train_log.csv")]
    assert len(losses) == 2 and losses[-1] < losses[0]
    model, stats, payload = load_model(visual_base.checkpoint, PEN)
    assert isinstance(model, VisualPolicy) and payload["arch"] == "diffusion"
    assert payload["vision"]["config"]["pool"] == 2 and model.encoder.out_dim == 16 + 24 == payload["obs_dim"]
    assert np.allclose(model.encoder.state_mean.numpy(), stats.obs_mean[:24])
    make_base, chunk, _ = load_base(get_task(PEN), "diffusion", visual_base.checkpoint, obs_mode="rgb")
    assert chunk == 4 and make_base.encoder.out_dim == 40
    frames = np.zeros((2, 128, 128, 3), np.uint8)
    embedding = make_base.encoder(np.zeros((2, 45), np.float32), frames)
    action = make_base(2, seed=0).act(torch.from_numpy(embedding))
    assert action.shape == (2, 24) and torch.isfinite(action).all()
    with pytest.raises(BenchError, match="sees camera frames .*--obs-mode rgb"):
        load_base(get_task(PEN), "diffusion", visual_base.checkpoint)
    with pytest.raises(BenchError, match="is an image base"):
        load_frozen_policy(visual_base.checkpoint, 1)
    rows = probe_base(PEN, "diffusion", visual_base.checkpoint, noise=[], offsets=[], episodes=1, num_envs=1)
    assert [r["perturbation"] for r in rows] == ["none"] and 0 <= rows[0]["success"] <= 1


def _csv_rows(path):
    import csv

    with open(path) as f:
        return [{k: float(v) for k, v in row.items() if v} for row in csv.DictReader(f)]


def test_methods_that_cannot_take_images_refuse_before_any_work():
    with pytest.raises(BenchError, match="rlpd cannot run on image observations .*those that can: .*policy_decorator"):
        resolve(PEN, "rlpd", "mlp", overrides=["obs_mode=rgb"])
    with pytest.raises(BenchError, match="maniskill/PushCube: obs_mode rgb is not available; choose state$"):
        resolve("maniskill/PushCube", "policy_decorator", "diffusion", overrides=["obs_mode=rgb"])  # no wrist camera
    with pytest.raises(BenchError, match="unknown obs_mode .depth.. Valid: rgb, state"):
        resolve(PEN, "policy_decorator", "diffusion", overrides=["obs_mode=depth"])
    specs, skipped = expand("all", PEN, 1, base="diffusion", overrides=["obs_mode=rgb"])
    methods = {s.method for s in specs}  # (plus any plugin an earlier test registered in this process)
    assert {"base", "policy_decorator", "residual_rl", "jsrl"} <= methods
    assert not methods & {"sac", "sac_finetune", "rlpd", "calql", "rot", "fish", "dipo", "ppo_finetune"}
    assert any("sac_finetune" in name and "image observations" in why for name, why in skipped)


@pytest.mark.parametrize("rl_encoder", ["frozen", "drq"])
def test_a_policy_decorator_image_run_killed_by_kill_9_resumes_exactly(visual_base, tmp_path, rl_encoder):
    tiny = ["sac.hidden=[32,32]", "sac.batch_size=32", "sac.learning_starts=60", "sac.training_freq=16",
            "engine.num_envs=2", "engine.eval_envs=2", "engine.eval_episodes=2", "engine.eval_every=240",
            "engine.checkpoint_every=160", "engine.log_every=80", "engine.threads=1", "method.H=200",
            f"rl_encoder={rl_encoder}"]
    common = ["train", PEN, "--method", "policy_decorator", "--base", "diffusion", "--obs-mode", "rgb",
              "--base-ckpt", str(visual_base.checkpoint), "--steps", "480", *[x for o in tiny for x in ("--set", o)],
              "--json"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    whole = tmp_path / "whole"
    subprocess.run(_bench(*common, "--out", str(whole)), check=True, env=env, capture_output=True)
    config = json.loads((whole / "config.json").read_text())["config"]
    assert config["obs_mode"] == "rgb"
    assert json.loads((whole / "run.json").read_text())["base_policy"]["encoder_dim"] == 40
    state = torch.load(next((whole / "checkpoints").glob("*.pt")), weights_only=False)
    buffer = state["buffer"]["data"]
    if rl_encoder == "drq":  # image replay: the state, then the frame's pixels as uint8
        assert buffer["obs"].shape[1] == 45 and buffer["obs:pixels"].dtype == torch.uint8
        assert buffer["obs:pixels"].shape[1] == 128 * 128 * 3 and buffer["obs:pixels"].float().std() > 0
    else:  # embedding replay
        assert buffer["obs"].shape[1] == 40 and "obs:pixels" not in buffer
    cut = tmp_path / "cut"
    proc = subprocess.Popen(_bench(*common, "--out", str(cut)), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while _logged_step(cut) <= 240 and time.time() < deadline:  # past the first checkpoint (160)
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (cut / "DONE").exists(), "killed before it finished"
    subprocess.run(_bench(*common, "--out", str(cut)), check=True, env=env, capture_output=True)
    assert json.loads((cut / "run.json").read_text())["resumes"] == 1
    assert _comparable(cut) == _comparable(whole)


def test_image_replay_keeps_pixels_as_uint8_and_hands_them_back_exactly():
    from methods.replay import ReplayBuffer

    buffer = ReplayBuffer(8, {"obs": 5, "reward": 0}, pixels={"obs": 2})
    rows = torch.cat([torch.randn(4, 2), torch.randint(0, 256, (4, 3)).float()], 1)
    buffer.add({"obs": rows, "reward": torch.arange(4.0)})
    assert buffer.data["obs"].shape == (8, 2) and buffer.data["obs:pixels"].dtype == torch.uint8
    batch = buffer.sample(16, torch.Generator().manual_seed(0))
    by_reward = {int(r): o for r, o in zip(batch["reward"], batch["obs"], strict=True)}
    assert all(torch.equal(o, rows[i]) for i, o in by_reward.items())
    restored = ReplayBuffer(8, {"obs": 5, "reward": 0}, pixels={"obs": 2})
    restored.load_state_dict(buffer.state_dict())
    assert torch.equal(restored.data["obs:pixels"], buffer.data["obs:pixels"])


class _PlainHooks:
    """The method hooks of a plain SAC actor on the observation."""

    def actor_input(self, obs, batch, next_state):
        return obs

    def critic_action(self, actor_out, batch, next_state):
        return actor_out

    def critic_loss_extra(self, agent, batch, generator):
        return 0.0

    def actor_loss(self, agent, batch, default, log_prob):
        return default


def _drq_agent(critic_lr: float):
    from methods.base.vision import PixelEncoder, RawFrames
    from methods.sac import SACAgent, SACConfig

    torch.manual_seed(0)
    raw = RawFrames(3, (16, 16, 3))
    encoder = PixelEncoder(ImageEncoder(VisionConfig(features=8, shift=2, state="full"), 3, None), raw)
    cfg = SACConfig(hidden=(16,), batch_size=4, critic_lr=critic_lr, actor_lr=1e-2)
    return SACAgent(cfg, raw.out_dim, 2, raw.out_dim, 2, encoder=encoder), raw


def _frames_batch(raw, n=6):
    rows = torch.cat([torch.randn(n, 3), torch.randint(0, 256, (n, 16 * 16 * 3)).float()], 1)
    return {"obs": rows, "next_obs": rows.flip(0), "actor_out": torch.rand(n, 2) * 2 - 1,
            "reward": -torch.ones(n), "terminated": torch.zeros(n)}


def test_a_drq_agent_trains_its_encoder_through_the_critic_loss_alone():
    agent, raw = _drq_agent(critic_lr=1e-2)
    assert agent.critic.members[0][0].in_features == 8 + 3 + 2  # features and state, then the action
    assert agent.actor.trunk[0][0].in_features == 8 + 3
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    agent.update(_frames_batch(raw), _PlainHooks(), torch.Generator().manual_seed(1))
    changed = {k for k, v in agent.state_dict().items() if not torch.equal(v, before[k])}
    assert any(k.startswith("encoder.encoder.cnn") for k in changed) and any(k.startswith("actor.") for k in changed)
    assert not any("state_mean" in k or "state_std" in k for k in changed)
    # with the critic's learning rate at 0 the actor still learns, the encoder does not: the
    # actor loss reads its features detached
    agent, raw = _drq_agent(critic_lr=0.0)
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    agent.update(_frames_batch(raw), _PlainHooks(), torch.Generator().manual_seed(1))
    changed = {k for k, v in agent.state_dict().items() if not torch.equal(v, before[k])}
    assert any(k.startswith("actor.") for k in changed) and not any(k.startswith("encoder.") for k in changed)
    # acting encodes the frames without a shift: the same rows give the same actions
    rows = _frames_batch(raw)["obs"]
    x = agent.actor_features(rows)
    assert x.shape == (6, 11) and torch.equal(x, agent.actor_features(rows))


def test_rl_encoder_drq_needs_image_observations_and_the_sac_core():
    with pytest.raises(BenchError, match="rl_encoder=drq .*needs obs_mode=rgb and backbone=sac .*state, sac"):
        resolve(PEN, "policy_decorator", "diffusion", overrides=["rl_encoder=drq"])
    with pytest.raises(BenchError, match="unknown rl_encoder 'pixels'. Valid: drq, drq_base, frozen"):
        resolve(PEN, "policy_decorator", "diffusion", overrides=["obs_mode=rgb", "rl_encoder=pixels"])
    assert resolve(PEN, "policy_decorator", "diffusion", overrides=["obs_mode=rgb", "rl_encoder=drq_base"]).rl_encoder \
        == "drq_base"


def test_a_drq_update_keeps_every_tensor_on_the_learners_device(monkeypatch):
    """As tests/methods/test_device.py checks the other learners: on torch's meta device any
    tensor an update takes from the CPU raises."""
    from methods.replay import ReplayBuffer

    monkeypatch.setattr(torch.__future__, "_swap_module_params_on_conversion", True)
    meta = torch.device("meta")
    agent, raw = _drq_agent(critic_lr=1e-2)
    agent.to(meta)
    real_clip = torch.nn.utils.clip_grad_norm_  # torch's multi-tensor helpers refuse meta tensors by name
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_",
                        lambda params, max_norm, foreach=None, **kw: real_clip(params, max_norm, foreach=False, **kw))
    for optimizer in agent.optimizers().values():
        for group in optimizer.param_groups:
            group["foreach"] = False
    fields = {"obs": raw.out_dim, "next_obs": raw.out_dim, "actor_out": 2, "reward": 0, "terminated": 0}
    buffer = ReplayBuffer(8, fields, meta, pixels={"obs": 3, "next_obs": 3})
    buffer.add(_frames_batch(raw))
    losses = agent.update(buffer.sample(4, torch.Generator()), _PlainHooks(), torch.Generator())
    tensors = [*agent.parameters(), *agent.buffers(), *losses.values(), *buffer.data.values()]
    assert all(t.device == meta for t in tensors)
    assert buffer.data["obs:pixels"].dtype == torch.uint8
