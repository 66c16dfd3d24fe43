"""The task registry: one frozen ``TaskSpec`` per task id, queried by name.

A task is registered once (``register_task``) and looked up with ``get_task``. Everything a run
needs to know about a task before learning starts lives in its spec: where the env comes from,
its dimensions and horizon, how success is read, the paper's reference
numbers, and where its demonstrations come from.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tasks.errors import BenchError, unknown_choice


@dataclass(frozen=True)
class TaskSpec:
    """Everything about a task that does not depend on a method.

    Args:
        id: registry key, ``<suite>/<Name>``.
        suite: simulator family; selects the env builder (``maniskill`` or ``adroit``).
        env_id: the simulator's own id.
        control_mode: the controller the actions are expressed in (ManiSkill only).
        obs_dim: flat state-observation size in this project's simulator version.
        act_dim: action size; actions live in [-1, 1]^act_dim.
        proprio_dim: how many leading entries of the state are the robot's own joints (what an
            image policy gets beside its camera); None if the state does not start with them.
        obs_modes: the observation modes its env offers (``state``; ``rgb`` where the suite
            renders the task's cameras: ``tasks.envs.TaskEnv``).
        horizon: episode length limit in simulator steps (the paper's, appendix ``tab:tasks``).
        success_signal: how success is read, documented for users.
        success_from_obs: the env's success test read off observations ((N, D) -> (N,) bool), for
            labelling demonstrations that record no per-step success (offline data); None if the
            observation does not hold what the test needs.
        paper_base_success: the paper's offline success rates of its base policies (references).
        paper_obs_dim: the observation size the paper reports (ManiSkill2 differs from ManiSkill3).
        demo_source: ``motion_planning`` (generated here), ``minari`` or ``none``.
        minari_id: the D4RL dataset id in Minari, for Adroit.
        paper_num_demos: how many demonstrations the paper trains its base policies on.
        source_model_ids: object variants the demonstrations (and base policy) use.
        target_model_ids: held-out object variants used for online refinement.
        env_kwargs: extra keyword arguments for the simulator's ``make``.
        unavailable_reason: set for tasks that cannot exist in this simulator version at all.
        notes: free text shown by ``bench list tasks --json``.
    """

    id: str
    suite: str
    env_id: str
    obs_dim: int
    act_dim: int
    horizon: int
    proprio_dim: int | None = None
    obs_modes: tuple[str, ...] = ("state",)
    control_mode: str | None = None
    success_signal: str = 'info["success"] at the step'
    success_from_obs: Callable[[np.ndarray], np.ndarray] | None = None
    paper_base_success: dict[str, float] = field(default_factory=dict)
    paper_obs_dim: int | None = None
    demo_source: str = "none"
    minari_id: str | None = None
    paper_num_demos: int | None = None
    source_model_ids: tuple[str, ...] = ()
    target_model_ids: tuple[str, ...] = ()
    env_kwargs: dict = field(default_factory=dict)
    unavailable_reason: str | None = None
    notes: str = ""

    @property
    def name(self) -> str:
        return self.id.split("/", 1)[1]

    def availability(self) -> tuple[bool, str]:
        """(available, reason). Cheap: checks installed packages and assets, builds no env."""
        if self.unavailable_reason:
            return False, self.unavailable_reason
        return suite_module(self.suite).check_available(self)

    def require_available(self) -> None:
        ok, reason = self.availability()
        if not ok:
            raise BenchError(f"task {self.id} is unavailable: {reason}")

    def model_ids(self, split: str) -> tuple[str, ...]:
        """Object variants for ``split`` in {"source", "target", "all"}; empty means the default set."""
        if split == "source":
            return self.source_model_ids
        if split == "target":
            return self.target_model_ids
        if split == "all":
            return ()
        raise unknown_choice("model-id split", split, ["source", "target", "all"])


_TASKS: dict[str, TaskSpec] = {}
_SUITES = {"maniskill": "tasks.maniskill", "adroit": "tasks.adroit"}
GYM_NAMESPACE = "bench"


def gym_id(task: str | TaskSpec) -> str:
    """The task's gymnasium id: ``bench/<Name>-v0`` (``gym.make("bench/Door-v0")``)."""
    name = task.name if isinstance(task, TaskSpec) else task.split("/", 1)[-1]
    return f"{GYM_NAMESPACE}/{name}-v0"


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add a task to the registry (ids are unique) and to gymnasium's, as ``gym_id(spec)``."""
    if spec.id in _TASKS:
        raise ValueError(f"task {spec.id!r} is already registered")
    if spec.suite not in _SUITES:
        raise ValueError(f"task {spec.id!r}: unknown suite {spec.suite!r}; known: {sorted(_SUITES)}")
    if not spec.id.startswith(spec.suite + "/"):
        raise ValueError(f"task id {spec.id!r} must start with its suite, '{spec.suite}/'")
    clash = [t.id for t in _TASKS.values() if t.name == spec.name]
    if clash:  # gymnasium ids carry the name only
        raise ValueError(f"task {spec.id!r}: the name {spec.name!r} is taken by {clash[0]!r}")
    _TASKS[spec.id] = spec
    _register_gym(spec)
    return spec


def _register_gym(spec: TaskSpec) -> None:
    import gymnasium as gym

    if gym_id(spec) not in gym.registry:  # a module reload registers again
        gym.register(gym_id(spec), entry_point="tasks.envs:TaskEnv", kwargs={"task": spec.id})


def register_suite(name: str, module: str) -> None:
    """Register a simulator family by the module that builds its envs (see tasks/maniskill.py)."""
    _SUITES[name] = module


def suite_module(suite: str):
    return importlib.import_module(_SUITES[suite])


def _ensure_catalog() -> None:
    import tasks.catalog  # noqa: F401  (fills the registry on first use)


def get_task(task_id: str) -> TaskSpec:
    _ensure_catalog()
    if task_id not in _TASKS:
        raise unknown_choice("task", task_id, _TASKS)
    return _TASKS[task_id]


def list_tasks(predicate: Callable[[TaskSpec], bool] | None = None) -> list[TaskSpec]:
    _ensure_catalog()
    specs = list(_TASKS.values())
    return [s for s in specs if predicate is None or predicate(s)]


def resolve_tasks(selector: str) -> list[TaskSpec]:
    """Expand ``all``, a suite name or a comma-separated list of ids into specs."""
    _ensure_catalog()
    out: list[TaskSpec] = []
    for part in (p.strip() for p in selector.split(",") if p.strip()):
        if part == "all":
            out.extend(_TASKS.values())
        elif part in _SUITES:
            out.extend(s for s in _TASKS.values() if s.suite == part)
        else:
            out.append(get_task(part))
    return list({spec.id: spec for spec in out}.values())
