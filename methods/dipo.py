"""DIPO's update (Yang et al. 2023, as the Policy Decorator paper runs it on Diffusion Policy,
``appendix:dipo_dpi``; methods_spec section 6): the agent the ``dipo`` method hands the engine in
place of SAC's.

Per update, on the engine's batch of executed transitions and on a batch of the method's own
diffusion memory (``ActionMemory``):
- **critic**: twin Q(s, executed chunk), y = r + gamma (1 - terminated) min Qbar(s', a'), a' the
  executed slice of a sequence sampled from the target actor (no entropy term);
- **action gradient** (``action_gradient``): the memory's executed chunks take K Adam steps on
  -min Q (learning rate eta, the batch's gradient norm clipped to dim(a) * ratio, clamped to
  [-1, 1]) and are written back, so each row keeps improving across updates;
- **actor**: the ordinary denoising loss on the memory's sequences with the improved executed
  slice and the predicted-but-unexecuted positions as sampled (the paper's modification for
  receding-horizon control);
- **targets**: Polyak averages of the critic and of the actor (DIPO's EMA target actor), the
  target actor sampled through a merged copy (``MergedCopy``: its adapters folded into plain
  weights before each update's sampling, the same function at float rounding, ~30% cheaper).

One sampler everywhere: acting, evaluation and the critic's a' all use the model's DDIM sampler,
the one the base acts with. The critic sees actions in the model's normalised units.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

from methods.finetune import MergedCopy
from methods.replay import ReplayBuffer
from methods.sac import EnsembleMLP, adam


def action_gradient(q: Callable[[torch.Tensor], torch.Tensor], actions: torch.Tensor, steps: int, lr: float, max_norm: float) -> torch.Tensor:
    """DIPO's relabelling: ``steps`` Adam steps (a fresh optimiser per batch, eps 1e-5) on the
    summed loss -q(actions), the batch's whole gradient clipped to ``max_norm``, actions clamped
    to [-1, 1] after each step. ``q``: (B, dim) -> (B,). Returns the improved actions, detached."""
    a = actions.detach().clone().requires_grad_(True)
    optim = torch.optim.Adam([a], lr=lr, eps=1e-5)
    for _ in range(steps):
        optim.zero_grad(set_to_none=True)
        (-q(a)).sum().backward()
        nn.utils.clip_grad_norm_([a], max_norm)
        optim.step()
        with torch.no_grad():
            a.clamp_(-1, 1)
    return a.detach()


class ActionMemory:
    """DIPO's diffusion memory, apart from the replay buffer: per decision the raw observation,
    the model's observation window and the whole predicted sequence, whose executed slice the
    action gradient rewrites (the critic keeps learning from the executed actions in the replay
    buffer). It grows with the run."""

    def __init__(self, fields: dict[str, int], capacity: int = 4096, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.rows = ReplayBuffer(capacity, fields, self.device)

    def __len__(self) -> int:
        return len(self.rows)

    def add(self, rows: dict[str, torch.Tensor]) -> None:
        n = len(next(iter(rows.values())))
        if len(self.rows) + n > self.rows.capacity:
            bigger = ReplayBuffer(2 * (len(self.rows) + n), self.rows.fields, self.device)
            for name, t in self.rows.data.items():  # never full, so its rows are in order
                bigger.data[name][:len(self.rows)] = t[:len(self.rows)]
            bigger.pos = bigger.size = len(self.rows)
            self.rows = bigger
        self.rows.add(rows)

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        index = torch.randint(0, len(self.rows), (batch_size,), generator=generator, device=generator.device)
        return index, {name: t[index] for name, t in self.rows.data.items()}

    def write(self, index: torch.Tensor, name: str, values: torch.Tensor) -> None:
        self.rows.data[name][index] = values

    def state_dict(self) -> dict:
        return self.rows.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.rows = ReplayBuffer(max(state["size"], 1), state["fields"], self.device)
        self.rows.load_state_dict(state)

    def to(self, device: torch.device) -> None:
        """Move the memory to the learner's device (``engine.device``)."""
        state, self.device = self.state_dict(), torch.device(device)
        self.load_state_dict(state)


class DIPOAgent(nn.Module):
    """Diffusion actor (the LoRA-adapted base model) and its Polyak target, twin critics and
    their target, and the optimisers (Adam, eps 1e-5, as DIPO). ``update`` has the engine's
    agent signature.

    Args:
        actor: the diffusion model with its adapters (only they have gradients).
        plain: a copy of the model without adapters, for the target's merged sampling.
        sac: the run's shared SAC settings: critic widths and LayerNorm, learning rates, tau,
            gamma (per decision), batch size.
        obs_dim / action_dim: the critic's observation and executed-chunk widths.
        action_steps / action_lr / action_ratio: the action gradient's K, eta and clip ratio
            (max norm = action_dim * ratio).
        grad_clip: gradient-norm clip of the critic and the actor (DIPO's 2).
    """

    def __init__(self, actor: nn.Module, plain: nn.Module, sac, obs_dim: int, action_dim: int, action_steps: int,
                 action_lr: float, action_ratio: float, grad_clip: float):
        super().__init__()
        self.sac = sac
        self.actor = actor
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self._target_sampler = MergedCopy(self.actor_target, plain)  # not a submodule: rebuilt from the target
        self.critic = EnsembleMLP(2, obs_dim + action_dim, sac.hidden, sac.critic_layer_norm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.action_steps, self.action_lr = action_steps, action_lr
        self.action_max_norm = action_dim * action_ratio
        self.grad_clip = grad_clip
        pairs = [(p, t) for p, t in zip(actor.parameters(), self.actor_target.parameters()) if p.requires_grad]
        self.trainable, self.trainable_target = [p for p, _ in pairs], [t for _, t in pairs]  # the rest is frozen
        self.actor_optim = adam(self.trainable, sac.actor_lr, sac, eps=1e-5)
        self.critic_optim = adam(self.critic.parameters(), sac.critic_lr, sac, eps=1e-5)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_optim": self.actor_optim, "critic_optim": self.critic_optim}

    def q_min(self, obs: torch.Tensor, action: torch.Tensor, target: bool = False,
              frozen: bool = False) -> torch.Tensor:
        """min over the twin critics; ``frozen``: gradients reach the action only."""
        net = self.critic_target if target else self.critic
        return net(torch.cat([obs, action], -1), frozen=frozen).min(0).values

    def _apply(self, fn, recurse: bool = True):
        """``.to(device)`` moves the merged copy's plain model too (not a submodule)."""
        super()._apply(fn, recurse)
        self._target_sampler.model._apply(fn, recurse)
        return self

    def update(self, batch: dict[str, torch.Tensor], method, generator: torch.Generator,
               actor: bool = True) -> dict[str, torch.Tensor]:
        """One DIPO update; ``method`` supplies the memory (``method.memory``) and the executed
        slice of a sequence (``method.executed``). Returns detached losses (no host sync)."""
        sac, executed = self.sac, method.executed
        with torch.no_grad():
            next_seq = self._target_sampler.refresh().sample(batch["window_next"], generator)
            q_next = self.q_min(batch["next_obs"], next_seq[:, executed].flatten(1), target=True)
            target = batch["reward"] + sac.gamma * (1 - batch["terminated"]) * q_next
        q_data = self.critic(torch.cat([batch["obs"], batch["actor_out"]], -1))
        critic_loss = F.mse_loss(q_data, target.expand_as(q_data), reduction="none").mean(1).sum()
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_grad = nn.utils.clip_grad_norm_(self.critic.parameters(), self.grad_clip, foreach=True)
        self.critic_optim.step()

        zero = torch.zeros(())
        actor_loss = actor_grad = gain = zero
        if actor:
            index, rows = method.memory.sample(sac.batch_size, generator)
            seq = rows["sequence"].view(sac.batch_size, -1, method.act_dim)
            before = seq[:, executed].flatten(1)
            improved = action_gradient(lambda a: self.q_min(rows["obs"], a, frozen=True), before,
                                       self.action_steps, self.action_lr, self.action_max_norm)
            with torch.no_grad():
                gain = (self.q_min(rows["obs"], improved) - self.q_min(rows["obs"], before)).mean()
            seq = seq.clone()
            seq[:, executed] = improved.view(len(improved), -1, method.act_dim)
            method.memory.write(index, "sequence", seq.flatten(1))
            actor_loss = self.actor.loss(rows["window"], seq, generator)
            self.actor_optim.zero_grad(set_to_none=True)
            actor_loss.backward()
            actor_grad = nn.utils.clip_grad_norm_(self.trainable, self.grad_clip, foreach=True)
            self.actor_optim.step()
            with torch.no_grad():
                torch._foreach_lerp_(self.trainable_target, self.trainable, sac.tau)
        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), sac.tau)
        return {"critic_loss": critic_loss.detach(), "q_mean": q_data.detach().mean(),
                "critic_grad_norm": critic_grad.detach(), "actor_loss": actor_loss.detach(),
                "actor_grad_norm": actor_grad.detach(), "action_gain": gain}
