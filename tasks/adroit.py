"""Adroit suite (gymnasium-robotics ``AdroitHand*-v1``, MuJoCo).

Observation modes: ``state`` (the env's vector) and ``rgb``, one 128x128 RGB frame from the
scenes' third-person ``vil_camera`` (the paper's Adroit image setting; the camera the visual
Adroit literature, RRL and VRL3, renders from; gymnasium's free default camera shows the hand
small in a corner), rendered
offscreen through EGL (``MUJOCO_GL=egl``; Mesa's software driver works, OSMesa fails with
gymnasium-robotics 1.4.2). Shadows, reflections and the skybox are off: on the CPU they cost
~60 ms of the ~80 ms per frame, and they only change shading and the background, never where the
hand, the object or the goal are (a policy trained on these frames sees the same frames online).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import io
import os

import gymnasium as gym
import numpy as np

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


IMAGE_SIZE = 128
CAMERA = "vil_camera"
CAMERAS = (CAMERA,)
IMAGE_SHAPE = (IMAGE_SIZE, IMAGE_SIZE, 3)  # cameras side by side (one here)
CHEAP_RENDERING = {"shadows": False, "reflections": False, "skybox": False}  # recorded with image demos


def make_env(spec: TaskSpec, model_split: str = "target", obs_mode: str = "state") -> gym.Env:
    """One Adroit env with the paper's horizon; ``info["success"]`` comes from the env; with
    ``obs_mode="rgb"`` it renders (``render``) at ``IMAGE_SIZE`` with the cheap settings."""
    del model_split  # Adroit has no object variants
    spec.require_available()
    if obs_mode == "state":
        return gym.make(spec.env_id, max_episode_steps=spec.horizon, **spec.env_kwargs)
    os.environ.setdefault("MUJOCO_GL", "egl")  # read when the first renderer is made
    env = gym.make(spec.env_id, max_episode_steps=spec.horizon, render_mode="rgb_array", width=IMAGE_SIZE,
                   height=IMAGE_SIZE, camera_name=CAMERA, **spec.env_kwargs)
    import mujoco

    viewer = env.unwrapped.mujoco_renderer._get_viewer("rgb_array")
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
        viewer.scn.flags[flag] = 0
    env.unwrapped.model.vis.quality.shadowsize = 0
    return env


def render(env: gym.Env) -> np.ndarray:
    """The current frame, (IMAGE_SIZE, IMAGE_SIZE, 3) uint8 (a copy: the renderer reuses its buffer)."""
    return np.array(env.render(), dtype=np.uint8)


def split_obs(env: gym.Env, obs) -> tuple[np.ndarray, np.ndarray]:
    """(state, frame) of an ``rgb`` env's observation: the state vector, and the frame rendered now."""
    return np.asarray(obs), render(env)


def render_settings() -> dict:
    """What decides the frames (keys image demos' caches)."""
    from importlib.metadata import version

    return {"size": IMAGE_SIZE, "camera": CAMERA, "rendering": CHEAP_RENDERING, "mujoco": version("mujoco")}
