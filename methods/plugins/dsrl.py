"""``dsrl`` and ``dsrl_na``: DSRL (Wagenmaker et al. 2025, arXiv 2506.15799), SAC in the frozen
Diffusion Policy's initial-noise space.

Each decision the noise policy outputs u in [-1, 1]^(pred_horizon * A); the base's deterministic DDIM
(eta 0, its own sampler and step count) denoises the initial noise ``w = action_magnitude * u`` at
the current observation window, and the env executes the base's executed chunk of that sequence
(``FrozenPolicy.chunk_from_noise``). The base is a black box: its weights never change and nothing
reads inside it but that map from (window, noise) to chunk. The latent is the whole predicted
sequence's initial noise (bench's Diffusion Policy predicts 16 steps and executes 4; DSRL's DPPO
bases predict only the executed chunk). Before learning starts the noise is the base's own, N(0, I)
(clipped to +-action_magnitude for ``dsrl``), so the warm-up collects the base's behaviour.

- ``dsrl`` (DSRL-SAC): plain SAC on (s, u): the critic scores the noise the policy chose.
- ``dsrl_na`` (DSRL-NA, noise aliasing): the critic Q^A learns on the executed chunk, the noise critic
  Q^W is distilled from it on the base's own noise and the policy ascends Q^W (``methods.dsrl``).

Defaults, traced to the official code (``ajwagen/dsrl``: ``cfg/robomimic/dsrl_can.yaml`` = C,
``train_dsrl.py`` = T, ``utils.py`` = U, ``env_utils.py`` = E; its Stable Baselines3 fork, a
submodule not stored here, read in the ``songgaogy/stable-baselines3-dsrl`` fork of it,
``stable_baselines3/dsrl/dsrl.py`` = N):

| setting | bench | official | |
|---|---|---|---|
| noise bound ``method.action_magnitude`` | dsrl 1.5, dsrl_na 1.0 | C ``action_magnitude: 1.5`` (DSRL-SAC's noise space, E ``DiffusionPolicyEnvWrapper``); DSRL-NA's policy acts in the chunk env's action space, [-1, 1] (N ``predict_diffused``) | follows |
| updates ``sac.utd`` | 5 per decision | C ``utd: 20`` per step of 4 envs (``train_freq: 1``, ``n_envs: 4``) | follows |
| noise-critic steps ``method.distill_ratio`` (dsrl_na) | 0.5 per update | C ``noise_critic_grad_steps: 10`` per 20 | follows (interleaved, not after the 20) |
| warm-up ``sac.learning_starts`` | 6004 decisions of the base's noise | C ``init_rollout_steps: 1501`` x 4 envs (U ``collect_rollouts``), then T ``learning_starts=1`` | follows |
| gamma / tau / batch | 0.99 per decision (chunk) / 0.005 / 256 | C ``discount``, ``tau``, ``batch_size`` | follows |
| lr (actor, critics, entropy) | 3e-4 | C ``actor_lr`` (SB3: one rate for all) | follows |
| noise policy's start | std 1 (log-std head at 0), mean ~0 | SB3's actor (T ``log_std_init=0.0``; its log-std a fresh Linear) | follows (bench's other actors start near-deterministic) |
| entropy | learned from 1.0 toward target 0 | C ``ent_coef: -1`` (auto, SB3 init 1.0), ``target_ent: 0.0`` | follows |
| critics / backup | 2 / min | C ``n_critics: 2``, ``critic_backup_combine_type: min`` | follows |
| LayerNorm critics | on | C ``use_layer_norm: True`` (actor and critic) | follows for critics; the actor has none |
| widths / activation | ``sac.hidden`` (3x256) / ReLU | 3x2048 / Tanh (C, T ``policy_kwargs``) | differs: CPU-sized, as the other baselines |
| grad clip | ``sac.max_grad_norm`` 50 | none (SB3's SAC) | differs (rarely binds) |
| evaluation | deterministic (tanh of the mean) | stochastic (U ``evaluate(deterministic=False)``) | differs: bench's protocol |
| observation | the current state (the base itself conditions on its window) | the current state (``cond_steps: 1``) | follows |
| DDIM steps | the base's own (``inference_steps``, 4) | C ``ddim_steps: 8`` of the DPPO base | the base's |
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from methods.dsrl import NoiseAliasedAgent, noise_policy
from methods.method import EVAL_BASE, WARMUP, ActOut, BasePolicyMethod, ChunkQueue, register_method


@dataclass
class DSRLConfig:
    """Args:
    action_magnitude: the noise policy's bound: the base denoises action_magnitude * u, u in [-1, 1]
        (DSRL-SAC: 1.5).
    """

    action_magnitude: float = 1.5

    def __post_init__(self):
        if self.action_magnitude <= 0:
            raise ValueError(f"action_magnitude must be > 0, got {self.action_magnitude}")


@dataclass
class DSRLNAConfig(DSRLConfig):
    """Args:
    action_magnitude: the noise policy's bound (DSRL-NA: the chunk env's action bounds, 1.0).
    distill_ratio: noise-critic distillation steps per update (DSRL-NA: 10 per 20 gradient steps).
    """

    action_magnitude: float = 1.0
    distill_ratio: float = 0.5

    def __post_init__(self):
        super().__post_init__()
        if self.distill_ratio < 0:
            raise ValueError(f"distill_ratio must be >= 0, got {self.distill_ratio}")


RUN_DEFAULTS = ("sac.gamma=0.99", "sac.tau=0.005", "sac.batch_size=256", "sac.actor_lr=3e-4", "sac.critic_lr=3e-4",
                "sac.utd=5", "sac.learning_starts=6004", "sac.target_entropy=0.0", "sac.init_entropy_coef=1.0",
                "sac.critic_layer_norm=True")


@register_method
class DSRL(BasePolicyMethod):
    name = "dsrl"
    description = "DSRL: SAC in the frozen Diffusion Policy's initial-noise space (Wagenmaker et al. 2025)"
    Config = DSRLConfig
    run_defaults = RUN_DEFAULTS
    clip_warmup = True  # DSRL-SAC's warm-up noise is clipped to the policy's bound (U ``collect_rollouts``)

    @classmethod
    def refuses_base(cls, arch: str) -> str | None:
        return None if arch == "diffusion" else \
            f"{cls.name} steers a Diffusion Policy's initial DDIM noise (--base diffusion), not {arch}"

    def __init__(self, cfg, ctx):
        super().__init__(cfg, ctx)
        model = self.base.model
        self.magnitude = cfg.action_magnitude
        self.horizon = model.config.pred_horizon
        self._eval_chunks = ChunkQueue(ctx.eval_envs, self.chunk, self.act_dim)
        self._decoder, self._center, self._half = model, self.base.norm.act_center, self.base.norm.act_half_range

    @property
    def noise_dim(self) -> int:
        return self.horizon * self.act_dim

    @property
    def actor_out_dim(self) -> int:
        return self.noise_dim

    def make_actor(self, sac_cfg):
        return noise_policy(sac_cfg, self.obs_dim, self.noise_dim)

    def _noise(self, obs: torch.Tensor, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(u in the policy's units, the initial noise w = magnitude * u) for a new chunk; in
        ``WARMUP`` u = n / magnitude, n ~ N(0, I) the base's own prior."""
        if mode == WARMUP:
            u = torch.randn(len(obs), self.noise_dim, generator=self.generator) / self.magnitude
            if self.clip_warmup:
                u = u.clamp(-1, 1)
        else:
            u = self.policy_output(obs, mode)
        return u, self.magnitude * u

    def act(self, obs, mode, step):
        self.base.push(obs)
        u, w = self._noise(obs, mode)
        return ActOut(self.base.chunk_from_noise(w), u)

    def observe(self, obs, active):
        self.base.push(obs, active)

    def after_decision(self, next_obs, final_obs, done):
        self.base.reset(done)
        return {}

    def eval_act(self, obs, mode):
        if mode == EVAL_BASE:
            return self.eval_base.act(obs)
        self.eval_base.push(obs)
        return self._eval_chunks.step(lambda need: self.eval_base.chunk_from_noise(self._noise(obs[need], mode)[1], need))

    def reset_eval(self, mask):
        self.eval_base.reset(mask)
        self._eval_chunks.reset(mask)

    def decode(self, window: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """(B, chunk * A) env actions: the base's DDIM chunk from initial noise ``noise`` (B,
        pred_horizon * A) at the flattened normalised windows ``window``, on the learner's device."""
        history = window.view(len(window), -1, self.obs_dim)
        chunk = self._decoder.predict(history, noise=noise)
        return (chunk * self._half + self._center).flatten(1)

    def to(self, device):
        """A copy of the base's network and normalisation on the learner's device, for ``decode``."""
        self._decoder = copy.deepcopy(self.base.model).to(device)
        self._center, self._half = self._center.to(device), self._half.to(device)

    def resolved(self) -> dict:
        return {"action_magnitude": self.magnitude, "noise_dim": self.noise_dim,
                "ddim_steps": self.base.model.config.inference_steps}


@register_method
class DSRLNA(DSRL):
    name = "dsrl_na"
    description = ("DSRL-NA: DSRL with noise aliasing, an action critic distilled into the noise critic "
                   "the noise policy ascends (Wagenmaker et al. 2025)")
    Config = DSRLNAConfig
    clip_warmup = False  # DSRL-NA's warm-up noise is the base's unclipped N(0, I)

    @property
    def actor_out_dim(self) -> int:  # what the buffer stores: the executed chunk, Q^A's action
        return self.chunk * self.act_dim

    @property
    def window_dim(self) -> int:
        return self.base.history_len * self.obs_dim

    def extra_fields(self) -> dict[str, int]:
        return {"window": self.window_dim, "window_next": self.window_dim}

    def make_agent(self, sac_cfg):
        return NoiseAliasedAgent(sac_cfg, self.obs_dim, self.noise_dim, self.chunk * self.act_dim,
                                 self.cfg.distill_ratio)

    def act(self, obs, mode, step):
        self.base.push(obs)
        window = self.base.window().flatten(1)
        _, w = self._noise(obs, mode)
        chunk = self.base.chunk_from_noise(w)
        return ActOut(chunk, chunk.flatten(1), {"window": window})

    def after_decision(self, next_obs, final_obs, done):
        window_next = self.base.peek_window(final_obs).flatten(1)
        self.base.reset(done)
        return {"window_next": window_next}

    def resolved(self) -> dict:
        return {**super().resolved(), "distill_ratio": self.cfg.distill_ratio}
