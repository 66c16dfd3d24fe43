"""Adroit suite (gymnasium-robotics ``AdroitHand*-v1``, MuJoCo)."""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import io

import gymnasium as gym

from tasks.registry import TaskSpec


@functools.lru_cache(maxsize=1)
def _register() -> None:
    # Its import prints a notice about the Dense envs' rewards, which bench does not use.
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def check_available(spec: TaskSpec) -> tuple[bool, str]:
    for package in ("gymnasium_robotics", "mujoco"):
        if importlib.util.find_spec(package) is None:
            return False, f"{package} is not installed (pip install gymnasium-robotics==1.4.2 mujoco)"
    _register()
    if spec.env_id not in gym.registry:
        return False, f"{spec.env_id} is not registered by gymnasium-robotics"
    return True, ""


def make_env(spec: TaskSpec, model_split: str = "target") -> gym.Env:
    """One Adroit env with the paper's horizon; ``info["success"]`` comes from the env."""
    del model_split  # Adroit has no object variants
    spec.require_available()
    return gym.make(spec.env_id, max_episode_steps=spec.horizon, **spec.env_kwargs)
