"""ManiSkill3 suite: availability checks, single CPU-sim envs with flat state observations, and
ManiSkill's batched envs (``tasks.maniskill_batch``)."""

from __future__ import annotations

import functools
import importlib.util

import gymnasium as gym
import numpy as np

from tasks.errors import BenchError
from tasks.registry import TaskSpec
from tasks.vulkan import check_render_device, ensure_vulkan, explain_vulkan_failure, has_nvidia_gpu

SPLIT_ENV_IDS = {"TurnFaucet-v1": "BenchTurnFaucet-v1"}


@functools.lru_cache(maxsize=1)
def import_maniskill():
    """Import ManiSkill3 after choosing a Vulkan driver (it reads the ICD at import)."""
    ensure_vulkan()
    import mani_skill.envs  # noqa: F401  (registers the envs)

    _register_split_envs()
    return importlib.import_module("mani_skill")


def render_backend() -> str:
    """SAPIEN's render device: the GPU where there is one, else the CPU (lavapipe), said explicitly."""
    return "gpu" if has_nvidia_gpu() else "sapien_cpu"


@functools.lru_cache(maxsize=1)
def require_render_device() -> None:
    """Try the Vulkan driver once per process (a quarter second), so that a missing or broken
    one fails in one line here rather than inside every env or demo worker."""
    import_maniskill()
    from mani_skill.envs.utils.system.backend import parse_sim_and_render_backend

    check_render_device(parse_sim_and_render_backend("physx_cpu", render_backend()).render_device)


def missing_assets(env_id: str) -> list[str]:
    """Asset ids ManiSkill would try to download (and prompt for on stdin) for ``env_id``."""
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    missing = []
    for asset_id in REGISTERED_ENVS[env_id].asset_download_ids or []:
        if asset_id in assets.DATA_GROUPS:
            sources = assets.expand_data_group_into_individual_data_source_ids(asset_id)
            if not all(assets.is_data_source_downloaded(s) for s in sources):
                missing.append(asset_id)
        elif not assets.is_data_source_downloaded(asset_id):
            missing.append(asset_id)
    return missing


def check_available(spec: TaskSpec) -> tuple[bool, str]:
    if importlib.util.find_spec("mani_skill") is None:
        return False, "mani-skill is not installed (pip install mani-skill==3.0.1)"
    from mani_skill.utils.registration import REGISTERED_ENVS

    if spec.env_id not in REGISTERED_ENVS:
        import_maniskill()
    if spec.env_id not in REGISTERED_ENVS:
        return False, f"{spec.env_id} is not a ManiSkill3 env"
    missing = missing_assets(spec.env_id)
    if missing:
        commands = "; ".join(f"python -m mani_skill.utils.download_asset {m}" for m in missing)
        return False, f"assets not downloaded; run: {commands}"
    return True, ""


# ``rgb`` (the tasks whose spec lists it): the paper's TurnFaucet camera setting, 64x64 frames from the base camera and the hand
# camera (the Panda with its wrist camera, ``panda_wristcam``: the same arm, joints and state),
# side by side in one (64, 128, 3) frame. RGB only (the paper's is RGBD).
CAMERAS = ("base_camera", "hand_camera")
CAMERA_SIZE = 64
IMAGE_SHAPE = (CAMERA_SIZE, CAMERA_SIZE * len(CAMERAS), 3)


def make_env(spec: TaskSpec, model_split: str = "target", obs_mode: str = "state") -> gym.Env:
    """One CPU-sim env: numpy float32 observations of size ``spec.obs_dim``, ``info["success"]``.

    Terminations of the simulator are ignored: the caller decides when an episode ends.
    """
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    return CPUGymWrapper(make_batched_env(spec, model_split, obs_mode), ignore_terminations=True)


def make_batched_env(spec: TaskSpec, model_split: str = "target", obs_mode: str = "state", num_envs: int = 1,
                     sim_backend: str = "physx_cpu") -> gym.Env:
    """ManiSkill's own env: ``num_envs`` envs in one scene (more than one needs ``physx_cuda``),
    batched torch tensors in and out, the simulator's terminations and time limit not acted on."""
    spec.require_available()  # before gym.make, which would prompt on stdin for assets
    require_render_device()
    kwargs = dict(spec.env_kwargs)
    if obs_mode == "rgb":  # the state as well, for the robot's joints beside the frames
        kwargs.update(robot_uids="panda_wristcam", sensor_configs=dict(width=CAMERA_SIZE, height=CAMERA_SIZE))
    env_id = spec.env_id
    model_ids = spec.model_ids(model_split) if spec.source_model_ids else ()
    if model_ids:
        env_id, kwargs["model_ids"] = SPLIT_ENV_IDS[spec.env_id], model_ids
    try:
        return gym.make(
            env_id, obs_mode="state" if obs_mode == "state" else "state+rgb", control_mode=spec.control_mode,
            sim_backend=sim_backend, num_envs=num_envs,
            render_mode=None, render_backend=render_backend(), reward_mode="sparse",
            max_episode_steps=spec.horizon, **kwargs,
        )
    except RuntimeError as error:
        raise (explain_vulkan_failure(error) or error) from error


def split_obs(env, obs: dict) -> tuple[np.ndarray, np.ndarray]:
    """(state, frame) of an ``rgb`` env's observation: the state vector (as in ``state`` mode), and
    the cameras' frames side by side."""
    cameras = obs["sensor_data"]
    return np.asarray(obs["state"]), np.concatenate([np.asarray(cameras[c]["rgb"]) for c in CAMERAS], axis=1)


def render_settings() -> dict:
    from importlib.metadata import version

    return {"shape": list(IMAGE_SHAPE), "cameras": list(CAMERAS), "mani_skill": version("mani_skill")}


def _register_split_envs() -> None:
    """TurnFaucet restricted to a list of faucet model ids (source vs held-out target objects)."""
    from mani_skill.envs.tasks.tabletop.turn_faucet import TurnFaucetEnv
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    if "BenchTurnFaucet-v1" in REGISTERED_ENVS:
        return

    @register_env("BenchTurnFaucet-v1", max_episode_steps=200,
                  asset_download_ids=["partnet_mobility_faucet"])
    class TurnFaucetSplitEnv(TurnFaucetEnv):
        def __init__(self, *args, model_ids=(), **kwargs):
            self._bench_model_ids = tuple(model_ids)
            super().__init__(*args, **kwargs)

        def _load_scene(self, options: dict):
            if self._bench_model_ids:
                unknown = set(self._bench_model_ids) - set(self.train_info)
                if unknown:
                    raise BenchError(f"unknown faucet model ids {sorted(unknown)}")
                self.all_model_ids = np.array(self._bench_model_ids)
            super()._load_scene(options)
