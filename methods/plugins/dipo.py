"""DIPO fine-tuning of a Diffusion Policy base (the paper's basic RL for Diffusion Policy,
``appendix:dipo_dpi``; the update is ``methods.dipo``).

The actor is the base's own U-Net with LoRA on every layer (``methods.finetune.add_adapters``),
so before its first update it samples exactly as the base does. Each decision samples a whole
sequence at the base's observation window, executes its action chunk, stores the transition
(the executed chunk is the critic's action) and puts the sequence into the diffusion memory,
where the action gradient later improves the executed slice and leaves the rest as sampled.
DIPO explores through the diffusion noise alone: no random warm-up, no extra noise.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from methods.dipo import ActionMemory, DIPOAgent
from methods.finetune import add_adapters
from methods.method import EVAL_BASE, ActOut, BasePolicyMethod, ChunkQueue, register_method


@dataclass
class DIPOOptions:
    """Args (DIPO's defaults, methods_spec section 6):
    action_steps: Adam steps of the action gradient per update (K).
    action_lr: the action gradient's learning rate (eta).
    action_ratio: its gradient-norm clip is (executed chunk width) * ratio.
    grad_clip: gradient-norm clip of the critic and of the actor.
    lora_rank / lora_alpha: the U-Net's LoRA adapters (update alpha / rank * B A).
    """

    action_steps: int = 20
    action_lr: float = 0.03
    action_ratio: float = 0.1
    grad_clip: float = 2.0
    lora_rank: int = 8
    lora_alpha: float = 16.0

    def __post_init__(self):
        if self.action_steps < 1 or self.lora_rank < 1:
            raise ValueError("action_steps and lora_rank must be >= 1")
        if min(self.action_lr, self.action_ratio, self.grad_clip, self.lora_alpha) <= 0:
            raise ValueError("action_lr, action_ratio, grad_clip and lora_alpha must be > 0")


@register_method
class DIPO(BasePolicyMethod):
    name = "dipo"
    description = ("DIPO: the Diffusion Policy base with LoRA as actor, improved by action-gradient relabelling "
                   "of executed chunks and its denoising loss")
    Config = DIPOOptions
    random_warmup = False  # the base-initialised actor explores through its own noise

    @classmethod
    def refuses_base(cls, arch: str) -> str | None:
        return None if arch == "diffusion" else f"dipo fine-tunes a Diffusion Policy base (--base diffusion), not {arch}"

    def __init__(self, cfg, ctx):
        super().__init__(cfg, ctx)
        model = self.base.model
        self.executed = model.executed
        self.window_dim = self.base.history_len * self.obs_dim
        self.memory = ActionMemory({"obs": self.obs_dim, "window": self.window_dim,
                                    "sequence": model.config.pred_horizon * self.act_dim})
        self.eval_generator = torch.Generator().manual_seed(ctx.seed + 104729)
        self._eval_chunks = ChunkQueue(ctx.eval_envs, self.chunk, self.act_dim)

    def extra_fields(self) -> dict[str, int]:
        return {"window": self.window_dim, "window_next": self.window_dim}

    def make_agent(self, sac_cfg):
        c, actor = self.cfg, copy.deepcopy(self.base.model)
        self.adapters = add_adapters(actor, c.lora_rank, c.lora_alpha)
        return DIPOAgent(actor, copy.deepcopy(self.base.model), sac_cfg, self.obs_dim, self.chunk * self.act_dim,
                         c.action_steps, c.action_lr, c.action_ratio, c.grad_clip)

    def _chunk(self, window: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(sequence (n, pred, A) in model units, its executed chunk as env actions (n, chunk, A))."""
        sequence = self.agent.actor.sample(window, generator)
        return sequence, self.base.norm.unaction(sequence[:, self.executed]).clamp(-1, 1)

    def act(self, obs, mode, step):
        self.base.push(obs)
        window = self.base.window().flatten(1)
        sequence, action = self._chunk(window, self.generator)
        self.memory.add({"obs": obs, "window": window, "sequence": sequence.flatten(1)})
        return ActOut(action, sequence[:, self.executed].flatten(1), {"window": window})

    def observe(self, obs, active):
        self.base.push(obs, active)

    def after_decision(self, next_obs, final_obs, done):
        window_next = self.base.peek_window(final_obs).flatten(1)
        self.base.reset(done)
        return {"window_next": window_next}

    def eval_act(self, obs, mode):
        if mode == EVAL_BASE:
            return self.eval_base.act(obs)
        self.eval_base.push(obs)
        return self._eval_chunks.step(lambda need: self._chunk(self.eval_base.window()[need].flatten(1),
                                                               self.eval_generator)[1])

    def reset_eval(self, mask):
        self.eval_base.reset(mask)
        self._eval_chunks.reset(mask)

    def train_metrics(self) -> dict[str, float]:
        return {"memory_rows": float(len(self.memory))}

    def resolved(self) -> dict:
        return {"lora_rank": self.cfg.lora_rank, "adapters": len(self.adapters),
                "trainable_parameters": sum(p.numel() for p in self.agent.trainable)}

    def to(self, device: torch.device) -> None:
        self.memory.to(device)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "memory": self.memory.state_dict(),
                "eval_generator": self.eval_generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.memory.load_state_dict(state["memory"])
        self.eval_generator.set_state(state["eval_generator"])

    def eval_state(self) -> dict:
        return {**super().eval_state(), "eval_generator": self.eval_generator.get_state()}

    def load_eval_state(self, state: dict) -> None:
        super().load_eval_state(state)
        self.eval_generator.set_state(state["eval_generator"])
