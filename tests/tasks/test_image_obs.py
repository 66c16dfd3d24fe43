"""Image observations (``obs_mode=rgb``) on Adroit and ManiSkill, and state demos re-rendered as image demos:
shapes and dtypes, gymnasium's checker, the same seed giving the same frames, the state part
unchanged, and a replay that leaves its record refused with the episode and step named."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from tasks.dataset import DemoDataset
from tasks.envs import make_env
from tasks.errors import BenchError
from tasks.image_demos import image_demos, load_images


def test_adroit_rgb_observations_are_uint8_frames_beside_the_unchanged_state():
    env, plain = make_env("adroit/Pen", obs_mode="rgb"), make_env("adroit/Pen")
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"state", "rgb"} and obs["rgb"].shape == (128, 128, 3) and obs["rgb"].dtype == np.uint8
    assert np.array_equal(obs["state"], plain.reset(seed=3)[0])
    assert obs["rgb"].std() > 10, "a rendered scene, not a blank frame"
    action = np.full(24, 0.3, np.float32)
    after, *_ = env.step(action)
    assert np.array_equal(after["state"], plain.step(action)[0]) and not np.array_equal(after["rgb"], obs["rgb"])
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    assert np.array_equal(again["rgb"], obs["rgb"]) and not np.array_equal(other["rgb"], obs["rgb"])
    env.close()
    plain.close()
    check_env(make_env("adroit/Pen", obs_mode="rgb").unwrapped, skip_render_check=True)


def test_maniskill_rgb_observations_are_its_two_cameras_side_by_side_beside_the_unchanged_state():
    env, plain = make_env("maniskill/StackCube", obs_mode="rgb"), make_env("maniskill/StackCube")
    obs, _ = env.reset(seed=3)
    assert obs["rgb"].shape == (64, 128, 3) and obs["rgb"].dtype == np.uint8
    assert np.array_equal(obs["state"], plain.reset(seed=3)[0])  # the wrist camera changes no joint
    base, hand = obs["rgb"][:, :64], obs["rgb"][:, 64:]
    assert base.std() > 10 and hand.std() > 10 and not np.array_equal(base, hand)
    action = np.array([0.5, 0.0, -0.5, 1.0], np.float32)
    after, *_ = env.step(action)
    assert np.array_equal(after["state"], plain.step(action)[0]) and not np.array_equal(after["rgb"], obs["rgb"])
    again, _ = env.reset(seed=3)
    assert np.array_equal(again["rgb"], obs["rgb"])
    env.close()
    plain.close()


def test_a_mode_a_suite_lacks_is_refused_in_one_line():
    with pytest.raises(BenchError, match=r"^adroit/Pen: obs_mode 'depth' is not available; choose state, rgb$"):
        make_env("adroit/Pen", obs_mode="depth")


def _record(path, seeds, steps=12, task="adroit/Pen", keep_seeds=False):
    """Short episodes from seeded resets, random actions, saved as a state demo file (with each
    episode's seed if ``keep_seeds``, as ManiSkill's demos record it)."""
    env, rng = make_env(task, terminate_on_success=False), np.random.default_rng(0)
    obs, act, lengths = [], [], []
    for seed in seeds:
        o, _ = env.reset(seed=seed)
        for _ in range(steps):
            a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            obs.append(o)
            act.append(a)
            o, *_ = env.step(a)
        lengths.append(steps)
    env.close()
    extra = {"seeds": np.array(seeds)} if keep_seeds else {}
    np.savez(path, observations=np.array(obs), actions=np.array(act), episode_lengths=np.array(lengths),
             meta=json.dumps({"source": "test"}), **extra)
    return DemoDataset.load(path)


def test_maniskill_demos_rerender_from_their_recorded_seeds_exactly(tmp_path):
    dataset = _record(tmp_path / "stack.npz", seeds=(7, 9), steps=4, task="maniskill/StackCube", keep_seeds=True)
    rendered = load_images(image_demos("maniskill/StackCube", dataset, seeds=[], cache=tmp_path / "cache"))
    assert rendered.meta["max_drift"] == 0.0 and [e.seed for e in rendered.episodes] == [7, 9]
    assert [e.images.shape for e in rendered.episodes] == [(4, 64, 128, 3)] * 2
    env = make_env("maniskill/StackCube", terminate_on_success=False, obs_mode="rgb")
    first, _ = env.reset(seed=9)
    after, *_ = env.step(dataset.episodes[1].actions[0])
    assert np.array_equal(rendered.episodes[1].images[0], first["rgb"])
    assert np.array_equal(rendered.episodes[1].images[1], after["rgb"])
    env.close()


def test_state_demos_rerender_to_the_frames_of_their_replay_and_are_cached(tmp_path):
    dataset = _record(tmp_path / "pen.npz", seeds=(10, 12))
    path = image_demos("adroit/Pen", dataset, seeds=range(5, 20), cache=tmp_path / "cache")
    loaded = load_images(path)
    frames = [e.images for e in loaded.episodes]
    with np.load(path) as data:
        assert data["seeds"].tolist() == [10, 12] and data["images"].dtype == np.uint8
    assert [f.shape for f in frames] == [(12, 128, 128, 3)] * 2
    env = make_env("adroit/Pen", terminate_on_success=False, obs_mode="rgb")
    first, _ = env.reset(seed=12)
    assert np.array_equal(frames[1][0], first["rgb"])
    for t in range(3):
        obs, *_ = env.step(dataset.episodes[1].actions[t])
        assert np.array_equal(frames[1][t + 1], obs["rgb"])
    assert np.abs(loaded.episodes[0].observations - dataset.episodes[0].observations).max() < 1e-4  # a short replay
    stamp = os.stat(path).st_mtime_ns
    assert image_demos("adroit/Pen", dataset, seeds=range(5, 20), cache=tmp_path / "cache") == path
    assert os.stat(path).st_mtime_ns == stamp, "cached: not rendered again"
    assert not list((tmp_path / "cache").rglob("*.tmp.npz"))


def test_a_demo_whose_replay_leaves_its_record_or_has_no_seed_is_an_error(tmp_path):
    dataset = _record(tmp_path / "pen.npz", seeds=(10, 11))
    dataset.episodes[1].actions[5:] = -dataset.episodes[1].actions[5:]  # the record no longer follows from them
    with pytest.raises(BenchError, match=r"demo 1 \(seed 11\): the replay leaves the recorded observations at step \d"):
        image_demos("adroit/Pen", dataset, seeds=range(5, 20), cache=tmp_path / "cache")
    with pytest.raises(BenchError, match=r"demo 0: no reset among seeds 0..2 gives its first observation"):
        image_demos("adroit/Pen", dataset, seeds=range(0, 3), cache=tmp_path / "cache")
    assert not list((tmp_path / "cache").rglob("*.npz"))
    kept = image_demos("adroit/Pen", dataset, seeds=range(5, 20), cache=tmp_path / "cache", drop_diverging=True)
    with np.load(kept) as data:
        meta = json.loads(str(data["meta"]))
        assert data["seeds"].tolist() == [10] and [d["demo"] for d in meta["dropped"]] == [1]


def test_bench_demos_renders_image_demos_and_refuses_bad_input_first(tmp_path):
    import subprocess
    import sys

    _record(tmp_path / "pen.npz", seeds=(3, 4), steps=6)
    def run(*extra, out="out"):
        return subprocess.run([sys.executable, "-m", "bench.cli", "demos", "adroit/Pen", "--from", str(tmp_path / "pen.npz"),
                               "--out", str(tmp_path / out), *extra], capture_output=True, text=True)

    done = run("--obs-mode", "rgb", "--replay-seeds", "0:10", "--json")
    assert done.returncode == 0, done.stderr[-1500:]
    summary = json.loads(done.stdout)
    assert summary["frames"] == 12 and summary["image_shape"] == [128, 128, 3] and summary["kept"] == 2
    assert summary["max_drift"] < 1e-4 and summary["path"].startswith(str(tmp_path / "out" / "image_demos"))
    bad = run("--obs-mode", "rgb", "--replay-seeds", "7")
    assert bad.returncode != 0 and bad.stderr.strip().splitlines() == [
        "bench: error: --replay-seeds expects A:B (integers, A < B), got '7'"]
    missed = run("--obs-mode", "rgb", "--replay-seeds", "100:110", out="elsewhere")  # not the cached file
    assert missed.returncode != 0 and "demo 0: no reset among seeds 100..109" in missed.stderr
    assert "Traceback" not in missed.stderr


class _MeanColour:
    """A stand-in for a base's frozen image encoder: the state and the frame's mean colour."""

    out_dim = 45 + 3

    def __call__(self, states, frames):
        return np.concatenate([states, frames.mean((1, 2)) / 255.0], 1)


@pytest.mark.parametrize("workers", [0, 2])
def test_vec_envs_hand_the_engine_encoded_images_as_flat_observations(workers):
    from tasks.envs import make_vec_env

    encoder = _MeanColour()
    with make_vec_env("adroit/Pen", 2, seed=1, obs_mode="rgb", encoder=encoder, workers=workers) as env:
        assert env.obs_dim == 48
        obs = env.reset()
        single = make_env("adroit/Pen", obs_mode="rgb")
        first, _ = single.reset(seed=env.current_seeds[1])
        assert obs.shape == (2, 48) and obs.dtype == torch.float32
        assert np.allclose(obs[1].numpy(), encoder(first["state"][None], first["rgb"][None])[0])
        action = np.full((2, 24), 0.2, np.float32)
        step = env.step(action)
        after, *_ = single.step(action[1])
        assert np.allclose(step.obs[1].numpy(), encoder(after["state"][None], after["rgb"][None])[0])
        assert torch.equal(step.final_obs, step.obs)  # nothing ended
        single.close()
    with pytest.raises(BenchError, match="image observations reach the engine only as an encoder's vectors"):
        make_vec_env("adroit/Pen", 1, seed=0, obs_mode="rgb")
