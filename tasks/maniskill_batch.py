"""ManiSkill3's batched simulation (many envs in one physics scene, on the GPU) as a pool of envs.

ManiSkill steps all of a scene's envs at once, with batched torch tensors in and out. This pool
answers the calls of the pools in ``tasks.workers`` (``reset(indices, seeds)``, ``step(indices,
actions)``, ``renew()``) with ``TaskEnv``'s per-env results, so ``VecTaskEnv`` keeps every rule of
the env contract (seeds, auto-reset, final observations, episode records) on its side. Three things
differ from one simulator per env and are handled here:

- resets: ManiSkill seeds an episode's torch draws from the first seed it is given, so each env is
  reset on its own, with its seed in every slot: an episode's start depends on its seed alone, as
  with one simulator per env (and on the CPU backend, one env, it is the same episode to the bit);
- steps: a scene steps every env, so the envs left out of a step (an action chunk's envs whose
  episode ended mid-chunk) get a zero action and are put back into their state from before it;
- the episode bookkeeping ``TaskEnv`` does per env (``tasks.envs.EpisodeTally``: sparse success
  reward, success once, return, length, the horizon) is kept here, one tally per env.

``physx_cuda`` is ManiSkill's GPU simulation; ``physx_cpu`` holds one env per process
(ManiSkill's limit), which is how this machine-independent code is tested without a GPU.
"""

from __future__ import annotations

import numpy as np
import torch

from tasks.envs import EpisodeTally
from tasks.errors import BenchError
from tasks.registry import TaskSpec

BACKENDS = ("physx_cuda", "physx_cpu")


class ManiSkillBatch:
    """``num_envs`` envs of a ManiSkill task in one batched ManiSkill env.

    Args:
        spec: a ManiSkill task.
        num_envs: envs in the scene (``physx_cpu``: exactly 1).
        sim_backend: ``physx_cuda`` or ``physx_cpu``.
        terminate_on_success / model_split: as ``TaskEnv``'s.
    """

    def __init__(self, spec: TaskSpec, num_envs: int, sim_backend: str = "physx_cuda",
                 terminate_on_success: bool = True, model_split: str = "target"):
        if spec.suite != "maniskill":
            raise BenchError(f"{spec.id}: batched simulation is ManiSkill's; this task is {spec.suite}'s")
        if sim_backend not in BACKENDS:
            raise BenchError(f"sim backend must be one of {', '.join(BACKENDS)}, got {sim_backend!r}")
        if sim_backend == "physx_cpu" and num_envs != 1:
            raise BenchError(f"ManiSkill's CPU simulation holds one env per scene, not {num_envs}: "
                             "use the GPU backend, or env workers")
        if sim_backend == "physx_cuda" and not torch.cuda.is_available():
            raise BenchError(f"the GPU simulation needs CUDA; torch {torch.__version__} sees no CUDA device")
        self.spec, self.num_envs, self.sim_backend = spec, num_envs, sim_backend
        self.terminate_on_success, self.model_split = terminate_on_success, model_split
        self.env = self._make()
        self.device = self.env.unwrapped.device
        self._tallies = [EpisodeTally(spec.horizon, terminate_on_success) for _ in range(num_envs)]

    def _make(self):
        from tasks.maniskill import make_batched_env

        return make_batched_env(self.spec, self.model_split, num_envs=self.num_envs, sim_backend=self.sim_backend)

    def __len__(self) -> int:
        return self.num_envs

    def reset(self, indices, seeds) -> list[np.ndarray]:
        rows = {}
        for i, seed in zip(indices, seeds, strict=True):
            obs, _ = self.env.reset(seed=[int(seed)] * self.num_envs,
                                    options={"env_idx": torch.tensor([int(i)], device=self.device)})
            rows[i] = obs[i].cpu().numpy()
            self._tallies[i].reset()
        return [rows[i] for i in indices]

    def step(self, indices, actions: np.ndarray) -> list[tuple]:
        indices = [int(i) for i in indices]
        batch = np.zeros((self.num_envs, self.spec.act_dim), np.float32)
        batch[indices] = actions[indices]
        resting = sorted(set(range(self.num_envs)) - set(indices))
        before = self.env.unwrapped.get_state_dict() if resting else None
        obs, _, _, _, info = self.env.step(torch.from_numpy(batch).to(self.device))
        if before is not None:
            self.env.unwrapped.set_state_dict(before, torch.tensor(resting, device=self.device))
        obs, success = obs.cpu().numpy(), info["success"].cpu().numpy().astype(bool)
        return [(obs[i].copy(), *self._tallies[i].step(bool(success[i]))) for i in indices]

    def renew(self) -> None:
        # One CPU scene is rebuilt, as the per-env simulators are at a checkpoint (exact resumes);
        # a GPU scene is kept: rebuilding one is slow and its physics is not bit-exact anyway.
        if self.sim_backend == "physx_cpu":
            self.env.close()
            self.env = self._make()

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
