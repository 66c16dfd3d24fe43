"""``rlpd``: RLPD (Ball et al. 2023), SAC from scratch whose every update batch is half demonstrations.

As the Policy Decorator paper runs it (methods_spec section 7): no base policy, a fresh Gaussian
actor; symmetric sampling (each batch ``offline_ratio`` demo transitions, the rest online);
LayerNorm critics; the shared engine's twin critics and update ratio instead of RLPD's ensemble
of 10 at UTD 20; no entropy term in the TD target, RLPD's setting for sparse rewards. The demos
are the ones the task's base is trained on, relabelled with the online sparse reward
(``methods.offline``).
"""

from __future__ import annotations

from dataclasses import dataclass

from methods.method import Method, register_method
from methods.offline import demo_transitions, summary
from tasks.errors import BenchError


@dataclass
class RLPDOptions:
    """Args:
    offline_ratio: share of each update batch drawn from the demonstrations (RLPD: 0.5).
    num_demos: demonstrations used (None: all of a file; generated demos: as many as base training
        uses, 100 for the quick profile).
    """

    offline_ratio: float = 0.5
    num_demos: int | None = None

    def __post_init__(self):
        if not 0 < self.offline_ratio < 1:
            raise ValueError(f"offline_ratio must be in (0, 1), got {self.offline_ratio}")
        if self.num_demos is not None and self.num_demos < 1:
            raise ValueError(f"num_demos must be >= 1, got {self.num_demos}")


@register_method
class RLPD(Method):
    name = "rlpd"
    description = "RLPD: SAC from scratch, half of every batch from the demonstrations"
    Config = RLPDOptions
    run_defaults = ("sac.critic_layer_norm=True", "sac.entropy_backup=False")

    def __init__(self, cfg: RLPDOptions, ctx):
        super().__init__(cfg, ctx)
        if ctx.demos is None:
            raise BenchError("rlpd needs demonstrations, and this run has no demo source")
        self._demo_summary: dict = {}

    @property
    def offline_ratio(self) -> float:
        return self.cfg.offline_ratio

    def offline_transitions(self):
        dataset = self.ctx.demos(self.cfg.num_demos)
        if self.cfg.num_demos is not None:
            if self.cfg.num_demos > dataset.num_episodes:
                raise BenchError(f"method.num_demos={self.cfg.num_demos} but the demonstrations hold "
                                 f"{dataset.num_episodes} episodes")
            dataset = type(dataset)(dataset.episodes[:self.cfg.num_demos], dataset.meta)
        episodes = demo_transitions(dataset, self.spec)
        self._demo_summary = summary(episodes)
        return episodes

    def resolved(self) -> dict:
        return {"offline_ratio": self.cfg.offline_ratio, "demos": self._demo_summary}
