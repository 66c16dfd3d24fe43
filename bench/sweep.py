"""Sweeps: methods x tasks x seeds (x an ablation grid) expanded into run specs.

A run spec is everything ``bench train`` needs plus where its directory goes:
``<out>/<task>/<method>/<variant>/seed=<k>``. The variant names the base and the overrides of
an ablation point (``bet``, ``bet-alpha=0.1``, ``bet-residual=0-progressive=1-bounded=1``), so
every run of a sweep has its own directory and a repeated sweep finds its runs again.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from bench.rundir import run_path
from tasks.errors import BenchError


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
        return run_path(out, self.task, self.method, self.variant, self.seed)

    def manifest_entry(self, out: str | Path) -> dict:
        return {"task": self.task, "method": self.method, "variant": self.variant, "seed": self.seed,
                "args": self.train_args(out)}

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


def ablation_points(method: str, family: str) -> list[tuple[str, tuple[str, ...]]]:
    """(variant suffix, overrides) of each point of ``method``'s ablation ``family``."""
    from methods.method import get_method

    cls = get_method(method)
    if family not in cls.ablations:
        raise BenchError(f"ablation {family!r} is declared by {', '.join(declaring(family))}, not {method}")
    return list(cls.ablations[family])


def declaring(family: str) -> list[str]:
    """The methods that declare ablation ``family`` (a one-line error naming the families if none)."""
    from methods.method import all_ablations

    families = all_ablations()
    if family not in families:
        raise BenchError(f"unknown ablation {family!r}. Valid: {', '.join(sorted(families))}")
    return families[family]


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: ``N`` is seeds 0..N-1; ``A-B`` is seeds A..B (``7-7``: seed 7 alone); a comma
    list names seeds and ranges (``0,3,5-9``). A study can so add seeds 10-19, or split its seeds
    between machines or queues, without naming the seeds it has."""
    text = text.strip()
    if text.isdigit():
        count = int(text)
        if count < 1:
            raise BenchError(f"--seeds must be >= 1, got {text}")
        return tuple(range(count))
    seeds = []
    for item in text.split(","):
        first, dash, last = (part.strip() for part in item.partition("-"))
        if not first.isdigit() or (dash and not last.isdigit()) or (not dash and last):
            raise BenchError(f"--seeds {text!r}: expected N (seeds 0..N-1), A-B or a list such as 0,3,5-9")
        low, high = int(first), int(last) if dash else int(first)
        if high < low:
            raise BenchError(f"--seeds {text!r}: the range {item.strip()} runs backwards")
        seeds += range(low, high + 1)
    return tuple(dict.fromkeys(seeds))  # a repeated seed is one run, first place kept


def expand(methods: str, tasks: str, seeds: int | Sequence[int], base: str = "bet", profile: str = "quick",
           ablation: str | None = None, overrides: list[str] | None = None, steps: int | None = None,
           demos: dict[str, str] | None = None, plugins: list[str] | None = None,
           variant: str | None = None) -> tuple[list[RunSpec], list[tuple[str, str]]]:
    """The sweep's run specs, and the (task, reason) pairs it skips as unavailable here.

    ``variant`` names what the overrides change (``mean_penalty=10`` gives the variant
    ``mlp-mean_penalty=10``), so changed runs sit beside the unchanged ones instead of clashing.

    ``demos`` maps task ids (or ``*`` for every task) to demonstration files for training bases.
    An override ``METHOD:key=value`` applies to that method's runs only (``policy_decorator:method.H=20000``).
    """
    from methods.method import get_method, list_methods, load_plugin, refusal
    from tasks.registry import resolve_tasks

    for path in plugins or []:
        load_plugin(path)
    if isinstance(seeds, int):  # a count, as --seeds N
        if seeds < 1:
            raise BenchError(f"--seeds must be >= 1, got {seeds}")
        seeds = range(seeds)
    if variant is not None and (not variant or "/" in variant or variant.startswith(".")):
        raise BenchError(f"--variant must be a non-empty name without '/', got {variant!r}")
    if methods == "all":
        method_names = [m.name for m in list_methods()]
    else:
        method_names = [m.strip() for m in methods.split(",") if m.strip()]
        for name in method_names:
            get_method(name)  # one-line error with the valid names
    if ablation is not None:  # the methods that declare this family (all of them when asked for all)
        owners = declaring(ablation)
        method_names = [m for m in method_names if m in owners]
        if not method_names:
            raise BenchError(f"ablation {ablation!r} is declared by {', '.join(owners)}, none of --methods {methods}")
    shared, per_method = _split_overrides(overrides or [], method_names)
    backbone, obs_mode = (next((item.split("=", 1)[1] for item in reversed(shared) if item.startswith(f"{key}=")),
                               default) for key, default in (("backbone", "sac"), ("obs_mode", "state")))
    specs, skipped = [], []
    for spec in resolve_tasks(tasks):
        ok, reason = spec.availability()
        if not ok:
            skipped.append((spec.id, reason))
            continue
        for name in method_names:
            cls = get_method(name)
            why = refusal(cls, base, backbone, obs_mode)
            if why:
                if methods != "all":
                    raise BenchError(why)
                skipped.append((f"{spec.id} {name}", why))
                continue
            uses_base = cls.uses_base
            run_base = base if uses_base else None
            points = ablation_points(name, ablation) if ablation else [("", ())]
            for suffix, extra in points:
                name_of_variant = "-".join(p for p in (run_base or "nobase", variant, suffix) if p)
                for seed in seeds:
                    specs.append(RunSpec(task=spec.id, method=name, seed=seed, base=run_base, profile=profile,
                                         variant=name_of_variant, overrides=(*shared, *per_method.get(name, ()), *extra),
                                         steps=steps,
                                         demos=(demos or {}).get(spec.id, (demos or {}).get("*")),
                                         plugins=tuple(plugins or ())))
    if not specs and not skipped:
        raise BenchError("the sweep is empty")
    return specs, skipped


def drop_refused_rollouts(specs: list[RunSpec], base_ckpts: dict[str, str], skip: bool
                          ) -> tuple[list[RunSpec], list[tuple[str, str]]]:
    """Each run's config validated; the runs whose method accepts the rollout mode its base will
    act in, and the (run, reason) pairs of those it refuses (``Method.refuses_rollout``). The mode is the run's
    ``base_rollout``, else its ``--base-ckpt`` checkpoint's preferred mode, else ``eval`` (the
    mode of the bases ``bench run`` trains). ``skip`` (``--methods all``) leaves refused runs
    out; otherwise the first refusal is the one-line error, before any run starts."""
    from bench.training import resolve
    from methods.base.frozen import load_model
    from methods.method import get_method

    preferred: dict[str, str] = {}
    configs: dict[tuple, object] = {}
    kept, skipped = [], []
    for spec in specs:
        key = (spec.task, spec.method, spec.base, spec.profile, spec.steps, spec.overrides)
        if key not in configs:  # validates the run's config: a bad --set fails here, in one line
            configs[key] = resolve(spec.task, spec.method, spec.base, spec.seed, spec.profile, spec.steps,
                                   list(spec.overrides))
        config = configs[key]
        if not spec.base:
            kept.append(spec)
            continue
        mode = config.base_rollout
        if mode is None and spec.task in base_ckpts:
            path = base_ckpts[spec.task]
            if path not in preferred:
                preferred[path] = load_model(path, spec.task)[2]["rollout_mode"]
            mode = preferred[path]
        why = get_method(spec.method).refuses_rollout(config.method, mode or "eval")
        if not why:
            kept.append(spec)
        elif skip:
            skipped.append((f"{spec.task} {spec.method} seed {spec.seed}", why))
        else:
            raise BenchError(why)
    return kept, skipped


def _split_overrides(overrides: list[str], methods: list[str]) -> tuple[list[str], dict[str, list[str]]]:
    shared, per_method = [], {}
    for item in overrides:
        prefix, sep, rest = item.partition(":")
        if sep and "=" not in prefix:
            if prefix not in methods:
                raise BenchError(f"--set {item}: {prefix!r} is not one of this sweep's methods ({', '.join(methods)})")
            per_method.setdefault(prefix, []).append(rest)
        else:
            shared.append(item)
    return shared, per_method


def plan(specs: list[RunSpec], out: str | Path) -> list[dict]:
    """Each run of the sweep with its directory and what ``bench train`` would do there (new,
    done, resumes, extends, refused: ``training.planned``), reading the directories only."""
    from bench.training import planned, resolve
    from methods.method import load_plugin

    records = {path: load_plugin(path) for spec in specs for path in spec.plugins}
    rows = []
    for spec in specs:
        config = resolve(spec.task, spec.method, spec.base, spec.seed, spec.profile, spec.steps, list(spec.overrides))
        rows.append({"task": spec.task, "method": spec.method, "variant": spec.variant, "seed": spec.seed,
                     "run_dir": str(spec.run_dir(out)),
                     "state": planned(spec.run_dir(out), config, [records[p] for p in spec.plugins])})
    return rows
