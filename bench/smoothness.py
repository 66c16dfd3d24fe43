"""Smoothness of stored policies, the paper's qualitative claim made a number ("our refined
approach exhibits significantly smoother behavior" than RL policies).

``bench smoothness DIR`` rolls out every done run's final policy (its last checkpoint, read only)
and, once per base checkpoint and run seed, the base alone, on the evaluation's fixed seeds (a
run's seed fixes its evaluation episodes, so each run is paired with its base on the very same
episodes; the base alone needs no checkpoint of the run), and reports per
episode the mean squared first difference of the actions, ||a_{t+1} - a_t||^2, and the action
jerk, the mean squared second difference ||a_{t+2} - 2 a_{t+1} + a_t||^2 (both averaged over
time steps and action dims), with success. Checkpoints are not in git (a study's README says how
to regenerate them), so each run keeps what was rolled out in ``smoothness.json`` beside its
results, with the step and episode count it holds: a study pooled across machines reports every
run rolled out on any of them, and ``--rerun`` rolls out again where the checkpoint is here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from bench import rundir
from tasks.errors import BenchError


class ReadOnlyStore:
    """A run directory's checkpoint for the engine to resume from; nothing is written back."""

    def __init__(self, run_dir: Path):
        self.files = rundir.RunFiles(run_dir)

    def load_checkpoint(self):
        return self.files.load_checkpoint()

    def write_evals(self, rows) -> None:
        pass

    def write_train(self, rows) -> None:
        pass

    def save_checkpoint(self, state) -> None:
        pass


def action_differences(actions: np.ndarray) -> tuple[float, float]:
    """(mean squared first difference, mean squared second difference) of one episode's (T, A)
    actions; NaN where the episode is too short."""
    first = np.diff(actions, axis=0)
    second = np.diff(actions, n=2, axis=0)
    return (float((first ** 2).mean()) if len(first) else float("nan"),
            float((second ** 2).mean()) if len(second) else float("nan"))


def recorded_rollouts(engine, mode: str, episodes: int, policy=None) -> list[dict]:
    """Per episode: success, length and the two action differences, from one evaluation of
    ``mode`` on the engine's fixed seeds; ``policy(obs)`` acts instead of the method if given."""
    method = engine.method
    n = engine.eval_env.num_envs
    current: list[list[np.ndarray]] = [[] for _ in range(n)]
    finished: list[list[np.ndarray]] = [[] for _ in range(n)]
    act, reset = method.eval_act, method.reset_eval

    def recording_act(obs, m):
        out = act(obs, m) if policy is None else policy(obs)
        for i in range(n):
            current[i].append(out[i].detach().clamp(-1, 1).numpy().copy())  # what the env executes
        return out

    def recording_reset(mask):
        for i in torch.nonzero(mask).flatten().tolist():
            if current[i]:
                finished[i].append(np.stack(current[i]))
            current[i] = []
        reset(mask)

    method.eval_act, method.reset_eval = recording_act, recording_reset
    try:
        result = engine.evaluate(mode, episodes)
    finally:
        method.eval_act, method.reset_eval = act, reset
    for i in range(n):
        if current[i]:
            finished[i].append(np.stack(current[i]))
    rows, taken = [], [0] * n
    for ep in result.episodes:  # each env's episodes finish in the order they were started
        i = ep.env_index
        actions = finished[i][taken[i]][:ep.length]
        taken[i] += 1
        first, jerk = action_differences(actions)
        rows.append({"success": float(ep.success_once), "length": ep.length, "first_diff": first, "jerk": jerk})
    return rows


def engine_from_run(run_dir: Path, eval_episodes: int, resume: bool = True):
    """The engine of a stored run, resumed from its last checkpoint (``resume``), writing nothing."""
    from bench.training import build_engine, file_sha256, load_base, resolve, stored_overrides
    from tasks.registry import get_task

    stored = rundir.read_json(run_dir / rundir.CONFIG)
    info = rundir.read_json(run_dir / rundir.INFO)
    config = stored["config"]
    resolved = resolve(config["task"], config["method_name"], config["base"], config["seed"],
                       config["base_profile"], overrides=stored_overrides(config) + [f"engine.eval_episodes={eval_episodes}"])
    make_base, chunk = None, 1
    if resolved.base:
        checkpoint = stored.get("base_checkpoint")
        if not checkpoint or not Path(checkpoint).exists():
            raise BenchError(f"{run_dir}: its base checkpoint is not on this machine ({checkpoint})")
        digest = (info.get("base_policy") or {}).get("sha256")
        if digest and file_sha256(checkpoint) != digest:  # the same path, retrained elsewhere
            raise BenchError(f"{run_dir}: the base checkpoint at {checkpoint} is not the one it ran with "
                             f"(sha256 {digest[:12]})")
        make_base, chunk, _ = load_base(get_task(resolved.task), resolved.base, checkpoint, resolved.base_rollout,
                                        resolved.obs_mode)
    demos = None
    if stored.get("demos"):
        from bench.bases import task_demos

        path = stored["demos"]
        demos = lambda num: task_demos(get_task(resolved.task), resolved.base_profile, path, num_demos=num,  # noqa: E731
                                       progress=False).dataset
    engine = build_engine(resolved, ReadOnlyStore(run_dir), make_base, chunk, progress=False, demos=demos)
    if resume and not engine.resume():
        engine.close()
        raise BenchError(f"{run_dir}: no checkpoint to roll out (checkpoints are not in git: `bench reproduce RUN_DIR --keep-checkpoints` makes it again)")
    return engine, stored.get("base_checkpoint"), info


RECORD = "smoothness.json"  # per run: its rollouts (and its base's, where it was the one to roll it out)


def _final_step(run_dir: Path) -> int:
    return int(float(rundir.read_evals(run_dir)[-1]["env_step"]))


def read_record(run_dir: Path, episodes: int) -> dict | None:
    """The run's recorded rollouts if they are of its final policy and ``episodes`` episodes."""
    try:
        record = rundir.read_json(run_dir / RECORD)
    except (FileNotFoundError, rundir.Damaged):
        return None
    if (record.get("episodes") != episodes or record.get("env_step") != _final_step(run_dir)
            or not isinstance(record.get("policy"), list)):
        return None  # another episode count, or a run extended since
    return record


def _base_label(info: dict, checkpoint: str | None) -> str:
    """``base (<cache key>, <sha256 prefix>)``: one base checkpoint path may hold other weights elsewhere."""
    digest = (info.get("base_policy") or {}).get("sha256")
    key = Path(checkpoint).parent.parent.name if checkpoint else "?"
    return f"base ({key}, {digest[:8]})" if digest else f"base ({key})"


def _recorded_base(record: dict | None, info: dict) -> tuple[str, int] | None:
    """(base label, seed) of the base rows a run's record holds: its base on that seed's episodes."""
    return (record["base"]["label"], info["seed"]) if record is not None and "base" in record else None


def _roll_out(run_dir: Path, episodes: int, record: dict | None, with_base: bool, progress) -> dict:
    """Roll out what ``record`` lacks (the run's policy; its base, if ``with_base``) and write the
    run's record; raises BenchError where the checkpoint or base is not here."""
    engine, checkpoint, info = engine_from_run(run_dir, episodes, resume=record is None)
    try:
        if record is None:
            progress(f"smoothness: {info['task']} {info['method']}/{run_dir.parent.name} seed={info['seed']}")
            record = {"episodes": episodes, "env_step": _final_step(run_dir), "uses_base": engine.method.uses_base,
                      "policy": recorded_rollouts(engine, "eval", episodes)}
        label = _base_label(info, checkpoint)
        if with_base and engine.method.uses_base and "base" not in record:
            # the checkpoint's base itself (a method's own EVAL_BASE may be another policy: FISH's VINN)
            progress(f"smoothness: {info['task']} {label} on seed {info['seed']}'s episodes")
            record["base"] = {"label": label, "rows": recorded_rollouts(engine, "eval_base", episodes,
                                                                        policy=engine.method.eval_base.act)}
    finally:
        engine.close()
    rundir.write_json(run_dir / RECORD, record)
    return record


def smoothness(root: Path, episodes: int = 50, base: bool = True, rerun: bool = False, progress=print) -> pd.DataFrame:
    """One row per rolled-out episode: task, policy (a method/variant, or ``base``), seed, success,
    length, first_diff, jerk. A run's own record serves where it holds ``episodes`` episodes of
    its final policy (``rerun``: rolled out again where possible); each base checkpoint is rolled
    out once per run seed, on that seed's episodes, by the first run of the seed that has or can
    give its rows (its base checkpoint is all it needs). Done runs with neither
    a record nor their checkpoint and base here are left out, each said through ``progress``;
    none left is an error."""
    runs = [d for d in rundir.find_runs(root) if (d / rundir.DONE).exists()]
    if not runs:
        raise BenchError(f"no done runs under {root}")
    records, skipped = [], []  # skipped: runs whose checkpoint or base is not on this machine
    for run_dir in runs:
        info = rundir.read_json(run_dir / rundir.INFO)
        if info.get("method") == "base":
            continue
        record = None if rerun else read_record(run_dir, episodes)
        if record is not None:
            progress(f"smoothness: {info['task']} {info['method']}/{run_dir.parent.name} seed={info['seed']} "
                     f"(recorded)")
        records.append((run_dir, info, record))
    # (base label, seed): the base alone on that seed's episodes, rolled out or recorded
    bases = {_recorded_base(r, info) for _, info, r in records} - {None}
    rows, drawn = [], set()
    for run_dir, info, record in records:
        checkpoint = rundir.read_json(run_dir / rundir.CONFIG).get("base_checkpoint")
        pair = (_base_label(info, checkpoint), info["seed"])
        with_base = (base and pair not in bases
                     and (record is None or (record.get("uses_base") and "base" not in record)))
        if record is None or with_base:
            try:
                record = _roll_out(run_dir, episodes, record, with_base, progress)
            except BenchError as error:
                if record is None:
                    skipped.append(str(error))
                    progress(f"smoothness: skipped {error}")
                    continue
                progress(f"smoothness: {pair[0]} not rolled out on seed {pair[1]}'s episodes: {error}")
        recorded = _recorded_base(record, info)
        if recorded:
            bases.add(recorded)
        keys = {"task": info["task"], "seed": info["seed"]}
        its_base = pair[0] if record.get("uses_base") else None
        rows += [{**keys, "policy": f"{info['method']}/{run_dir.parent.name}", "base": its_base, **row}
                 for row in record["policy"]]
        if base and recorded and recorded not in drawn:  # each base on each seed's episodes once
            drawn.add(recorded)
            label = recorded[0]
            rows += [{**keys, "policy": label, "base": label, **row} for row in record["base"]["rows"]]
    if not rows:
        raise BenchError(f"nothing under {root} to roll out: {skipped[0]}"
                         + (f" (and {len(skipped) - 1} more runs)" if len(skipped) > 1 else ""))
    return pd.DataFrame(rows)


def summarise(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per task and policy: runs, episodes, success, the mean first difference and jerk, and
    ``jerk_vs_base``: that jerk over the base's alone on the very same episodes (the bases its
    runs refined, on each run seed's episodes; episodes whose seed's base was not rolled out are
    left out of the ratio, NaN where none was), the paper's smoothness claim as one ratio. Jerk is
    heavy-tailed (a few violent episodes carry a mean), so ``median_jerk`` and ``median_vs_base``
    (the same ratio of medians) show the typical episode."""
    keys = ["task", "policy"]
    grouped = episodes.groupby(keys)
    frame = pd.DataFrame({"runs": grouped.seed.nunique(), "episodes": grouped.size(), "success": grouped.success.mean(),
                          "first_diff": grouped.first_diff.mean(), "jerk": grouped.jerk.mean(),
                          "median_jerk": grouped.jerk.median()})
    on = ["task", "base", "seed"]
    alone = episodes[episodes.policy == episodes.base]
    mine = episodes.merge(alone[on].drop_duplicates(), on=on)  # the episodes whose seed's base was rolled out
    # the base alone on those very episodes (each seed's once, however many of the group's runs had it)
    theirs = mine[["policy", *on]].drop_duplicates().merge(alone[[*on, "jerk"]], on=on).groupby(keys).jerk
    frame["jerk_vs_base"] = mine.groupby(keys).jerk.mean() / theirs.mean()  # NaN where no base was rolled out
    frame["median_vs_base"] = mine.groupby(keys).jerk.median() / theirs.median()
    return frame.reset_index()
