"""Sweeps: methods x tasks x seeds (x an ablation grid) expanded into run specs.

A run spec is everything ``bench train`` needs plus where its directory goes:
``<out>/<task>/<method>/<variant>/seed=<k>``. The variant names the base and the overrides of
an ablation point (``bet``, ``bet-alpha=0.1``, ``bet-residual=0-progressive=1-bounded=1``), so
every run of a sweep has its own directory and a repeated sweep finds its runs again.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

from tasks.errors import BenchError

ALPHA_GRID = (0.01, 0.03, 0.1, 0.3, 0.5)
H_GRID = (0, 30_000, 100_000, 300_000, 1_000_000)
ABLATIONS = ("components", "alpha", "H", "alpha_H", "actor_input", "critic_input")


@dataclass(frozen=True)
class RunSpec:
    task: str
    method: str
    seed: int
    base: str | None
    profile: str
    variant: str
    overrides: tuple[str, ...] = ()
    steps: int | None = None
    demos: str | None = None
    plugins: tuple[str, ...] = field(default=())

    def run_dir(self, out: str | Path) -> Path:
        return Path(out) / self.task / self.method / self.variant / f"seed={self.seed}"

    def train_args(self, out: str | Path) -> list[str]:
        """The ``bench train`` arguments of this run."""
        args = ["train", self.task, "--method", self.method, "--seed", str(self.seed), "--profile", self.profile,
                "--out", str(self.run_dir(out)), "--json"]
        if self.base:
            args += ["--base", self.base]
        if self.steps:
            args += ["--steps", str(self.steps)]
        if self.demos:
            args += ["--demos", self.demos]
        for item in self.overrides:
            args += ["--set", item]
        for plugin in self.plugins:
            args += ["--plugin", plugin]
        return args

    @property
    def label(self) -> str:
        return f"{self.task} {self.method} {self.variant} seed={self.seed}"


def ablation_points(kind: str) -> list[tuple[str, tuple[str, ...]]]:
    """(variant suffix, overrides) for each point of an ablation family of policy_decorator."""
    if kind == "components":
        return [(f"residual={int(r)}-progressive={int(p)}-bounded={int(b)}",
                 (f"method.residual={r}", f"method.progressive={p}", f"method.bounded={b}"))
                for r, p, b in itertools.product([True, False], repeat=3)]
    if kind == "alpha":
        return [(f"alpha={a}", (f"method.alpha={a}",)) for a in ALPHA_GRID]
    if kind == "H":
        return [(f"H={h}", (f"method.H={h}",)) for h in H_GRID]
    if kind == "alpha_H":  # the full grid, for heatmaps of final success per task
        return [(f"alpha={a}-H={h}", (f"method.alpha={a}", f"method.H={h}")) for a in ALPHA_GRID for h in H_GRID]
    if kind == "actor_input":
        return [(f"actor_input={v}", (f"method.actor_input={v}",)) for v in ("obs", "obs+base_action")]
    if kind == "critic_input":
        return [(f"critic_input={v}", (f"method.critic_input={v}",)) for v in ("sum", "concat", "res")]
    raise BenchError(f"unknown ablation {kind!r}. Valid: {', '.join(ABLATIONS)}")


def expand(methods: str, tasks: str, seeds: int, base: str = "bet", profile: str = "quick",
           ablation: str | None = None, overrides: list[str] | None = None, steps: int | None = None,
           demos: dict[str, str] | None = None,
           plugins: list[str] | None = None) -> tuple[list[RunSpec], list[tuple[str, str]]]:
    """The sweep's run specs, and the (task, reason) pairs it skips as unavailable here.

    ``demos`` maps task ids (or ``*`` for every task) to demonstration files for training bases.
    """
    from methods.method import get_method, list_methods, load_plugin
    from tasks.registry import resolve_tasks

    for path in plugins or []:
        load_plugin(path)
    if seeds < 1:
        raise BenchError(f"--seeds must be >= 1, got {seeds}")
    if methods == "all":
        method_names = [m.name for m in list_methods()]
    else:
        method_names = [m.strip() for m in methods.split(",") if m.strip()]
        for name in method_names:
            get_method(name)  # one-line error with the valid names
    if ablation is not None:
        ablation_points(ablation)  # validate
        if method_names != ["policy_decorator"]:
            method_names = ["policy_decorator"]
    specs, skipped = [], []
    for spec in resolve_tasks(tasks):
        ok, reason = spec.availability()
        if not ok:
            skipped.append((spec.id, reason))
            continue
        for name in method_names:
            uses_base = get_method(name).uses_base
            run_base = base if uses_base else None
            points = ablation_points(ablation) if ablation else [("", ())]
            for suffix, extra in points:
                variant = "-".join(p for p in (run_base or "nobase", suffix) if p)
                for seed in range(seeds):
                    specs.append(RunSpec(task=spec.id, method=name, seed=seed, base=run_base, profile=profile,
                                         variant=variant, overrides=tuple(overrides or ()) + extra, steps=steps,
                                         demos=(demos or {}).get(spec.id, (demos or {}).get("*")),
                                         plugins=tuple(plugins or ())))
    if not specs and not skipped:
        raise BenchError("the sweep is empty")
    return specs, skipped
