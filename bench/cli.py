"""The ``bench`` command line. Only this module reads argv.

User errors (``BenchError``, bad arguments) print one line on stderr and exit with status 2;
environment problems (``EnvironmentProblem``: driver, network, disk) one line and status 1.
With ``--json`` a command prints exactly one JSON object on stdout and its logs on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
from collections.abc import Callable

from tasks.errors import BenchError, EnvironmentProblem


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of usage + message
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


_json_out = sys.stdout  # the real stdout while a --json command runs with stdout redirected


def _emit_json(obj: dict) -> None:
    _json_out.write(json.dumps(obj) + "\n")
    _json_out.flush()


def cmd_list(args) -> int:
    if args.what == "methods":
        return _list_methods(args)
    from tasks.registry import list_tasks

    rows = []
    for spec in list_tasks():
        ok, reason = spec.availability()
        rows.append({"id": spec.id, "suite": spec.suite, "env_id": spec.env_id,
                     "control_mode": spec.control_mode, "obs_dim": spec.obs_dim,
                     "act_dim": spec.act_dim, "horizon": spec.horizon, "obs_modes": list(spec.obs_modes),
                     "available": ok,
                     "reason": reason, "demo_source": spec.demo_source,
                     "paper_base_success": spec.paper_base_success,
                     "notes": spec.notes})
    if args.json:
        _emit_json({"tasks": rows})
        return 0
    header = ["id", "suite", "obs", "act", "horizon", "obs modes", "available", "reason"]
    table = [[r["id"], r["suite"], str(r["obs_dim"]), str(r["act_dim"]), str(r["horizon"]), ",".join(r["obs_modes"]),
              "yes" if r["available"] else "no", r["reason"]] for r in rows]
    widths = [max(len(h), *(len(row[i]) for row in table)) for i, h in enumerate(header)]
    for row in [header, *table]:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    return 0


def _list_methods(args) -> int:
    from methods.method import list_methods

    for path in args.plugin:
        from methods.method import load_plugin

        load_plugin(path)
    rows = [{"name": m.name, "uses_base": m.uses_base, "learns": m.learns, "description": m.description,
             "ablations": sorted(m.ablations), "module": m.__module__} for m in list_methods()]
    if args.json:
        _emit_json({"methods": rows})
        return 0
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        print(f"{r['name'].ljust(width)}  {r['description']}")
    return 0


def cmd_demos(args) -> int:
    from tasks.demos import obtain

    seeds = _seed_range(args.replay_seeds)  # before any work
    if args.obs_mode != "state":
        from tasks.registry import get_task

        modes = get_task(args.task).obs_modes
        if args.obs_mode not in modes:
            raise BenchError(f"{args.task}: --obs-mode {args.obs_mode} is not available; choose {', '.join(modes)}")
    result = obtain(args.task, num=args.num, from_path=args.from_path, minari_id=args.minari,
                    out=args.out, workers=args.workers, seed=args.seed, force=args.force)
    summary = {"task": args.task, **result.summary()}
    if args.obs_mode == "rgb":
        return _image_demos(args, result, seeds, summary)
    if args.json:
        _emit_json(summary)
        return 0
    rate = summary["success_rate"]
    rate_text = "unknown (not recorded)" if rate is None else f"{rate:.0%}"
    print(f"{summary['episodes']} episodes ({summary['steps']} steps), success {rate_text}")
    if "attempts" in summary:
        print(f"generated from {summary['attempts']} attempts, {summary['failed']} failed, "
              f"in {summary['seconds']:.1f} s")
    print(f"dataset: {summary['path']}" + (" (cached)" if result.cached else ""))
    return 0


def _seed_range(text: str) -> range:
    try:
        first, last = (int(part) for part in text.split(":"))
    except ValueError:
        raise BenchError(f"--replay-seeds expects A:B (integers, A < B), got {text!r}") from None
    if not 0 <= first < last:
        raise BenchError(f"--replay-seeds expects A:B with 0 <= A < B, got {text!r}")
    return range(first, last)


def _image_demos(args, result, seeds: range, summary: dict) -> int:
    """``bench demos --obs-mode rgb``: the state demos re-rendered (``tasks.image_demos``)."""
    from pathlib import Path

    import numpy as np

    from tasks.demos import data_dir
    from tasks.image_demos import image_demos

    cache = Path(args.out) / "image_demos" if args.out else data_dir() / "image_demos"
    path = image_demos(args.task, result.dataset, seeds, cache, drop_diverging=args.drop_diverging)
    with np.load(path, allow_pickle=False) as data:
        meta, frames = json.loads(str(data["meta"])), data["images"].shape
    summary = {**summary, "path": str(path), "obs_mode": "rgb", "frames": frames[0], "image_shape": list(frames[1:]),
               "kept": len(result.dataset.episodes) - len(meta["dropped"]), "dropped": meta["dropped"],
               "max_drift": meta["max_drift"], "replayed_success": meta["replayed_success"]}
    if args.json:
        _emit_json(summary)
        return 0
    print(f"{summary['kept']} of {len(result.dataset.episodes)} demos re-rendered ({frames[0]} frames of "
          f"{'x'.join(map(str, frames[1:]))}), largest drift from the record {meta['max_drift']:.3g}, "
          f"replayed success {meta['replayed_success']:.0%}")
    for dropped in meta["dropped"]:
        print(f"dropped: {dropped['why']}")
    print(f"dataset: {path}")
    return 0


def cmd_quickstart(args) -> int:
    """The README's default job (``bench/quickstart.py``)."""
    from pathlib import Path

    from bench import quickstart

    def list_tasks():
        cmd_list(argparse.Namespace(what="tasks", json=False))

    if args.pipeline:
        return quickstart.run_pipeline_check(args.num, args.workers, Path(args.out or "results/quickstart_pipeline"),
                                             list_tasks)
    steps = quickstart.STEPS if args.steps is None else args.steps
    if args.seeds < 1 or steps < 1:
        raise BenchError(f"--seeds and --steps must be >= 1, got {args.seeds} and {steps}")
    return quickstart.run_quickstart(args.demos, args.seeds, steps, Path(args.out or "results/quickstart"), list_tasks)


def _set_threads(threads: int | None) -> None:
    """Torch's intra-op threads for this process: two processes each spinning torch's default
    (every core) on the same cores run several times slower than with one thread each."""
    if threads is None:
        return
    if threads < 1:
        raise BenchError(f"--threads must be >= 1, got {threads}")
    import torch

    torch.set_num_threads(threads)


def cmd_train_base(args) -> int:
    from bench.bases import checkpoint_near, obtain_base

    _set_threads(args.threads)
    result, demos = obtain_base(args.task, args.arch, args.profile, args.set, args.seed,
                                demos_path=args.demos, minari_id=args.minari,
                                num_demos=args.num_demos, force=args.force, obs_mode=args.obs_mode,
                                resume_from=args.resume_from)
    summary = {"task": args.task, "arch": args.arch, "profile": args.profile, "obs_mode": args.obs_mode,
               "demos": str(demos.path),
               **result.summary()}
    if args.target_success is not None:
        path, chosen = checkpoint_near(result.run_dir, args.target_success)
        summary.update(checkpoint=str(path), checkpoint_step=chosen["step"],
                       checkpoint_eval_success=chosen["success_once"])
    if args.json:
        _emit_json(summary)
        return 0
    print(f"{args.task} {args.arch}: best selection success {result.best_eval_success:.0%} at step "
          f"{result.best_step}; final success {result.final_success:.0%} over {result.final_episodes} "
          f"fresh episodes; {result.steps} steps in {result.wall_time:.0f} s"
          + (" (cached)" if result.cached else ""))
    print(f"checkpoint: {summary['checkpoint']}" + (
        f" (step {summary['checkpoint_step']}, selection success {summary['checkpoint_eval_success']:.0%})"
        if args.target_success is not None else ""))
    return 0


def cmd_probe_base(args) -> int:
    from bench.probe import NOISE, OFFSETS, parse_sizes, probe_base, render_probe

    _set_threads(args.threads)
    rows = probe_base(args.task, args.arch, args.ckpt,
                      noise=NOISE if args.noise is None else parse_sizes(args.noise),
                      offsets=OFFSETS if args.offsets is None else parse_sizes(args.offsets),
                      episodes=args.episodes, seed=args.seed, rollout_mode=args.rollout_mode,
                      num_envs=args.envs, progress=True)
    if args.json:
        _emit_json({"task": args.task, "checkpoint": args.ckpt, "rows": rows})
    else:
        print(render_probe(rows), end="")
    return 0


def cmd_train(args) -> int:
    from bench.training import train_online

    overrides = [*args.set, *([f"obs_mode={args.obs_mode}"] if args.obs_mode != "state" else [])]
    summary = train_online(args.task, args.method, base=args.base, seed=args.seed, profile=args.profile,
                           steps=args.steps, overrides=overrides, out=args.out, base_checkpoint=args.base_ckpt,
                           demos=args.demos, plugins=args.plugin, force=args.force)
    if args.json:
        from methods.method import get_method

        base = args.base if get_method(args.method).uses_base else None  # as run.json records it
        _emit_json({"task": args.task, "method": args.method, "base": base, "seed": args.seed, **summary})
    elif summary["status"] == "done":
        note = " (already done)" if summary.get("skipped") else ""
        print(f"{args.task} {args.method} seed {args.seed}: success {summary['base_success']:.2f} at step 0 -> "
              f"{summary['final_success']:.2f} final (best {summary['best_success']:.2f}) after "
              f"{summary['env_steps']} env steps, {summary['env_steps_per_s']} env-steps/s{note}")
        print(f"run directory: {summary['run_dir']}")
    else:
        print(f"run {summary['status']}: {summary['error']} ({summary['run_dir']})", file=sys.stderr)
    return 0 if summary["status"] == "done" else 1


def cmd_run(args) -> int:
    from pathlib import Path

    from bench import rundir
    from bench.executors import LocalPool, SlurmOptions, submit_slurm
    from bench.sweep import drop_refused_rollouts, expand, parse_seeds

    demos = _task_paths(args.demos, "--demos", default="*")
    if args.obs_mode != "state":
        args.set = [*args.set, f"obs_mode={args.obs_mode}"]
    specs, skipped = expand(args.methods, args.tasks, parse_seeds(args.seeds), base=args.base, profile=args.profile,
                            ablation=args.ablation, overrides=args.set, steps=args.steps, demos=demos,
                            plugins=args.plugin, variant=args.variant)
    out = Path(args.out)
    # validate every run's config before any work (a bad --set fails here, in one line), then
    # leave out (--methods all) or refuse the runs whose method refuses their base's rollout mode
    given_ckpts = _task_paths(args.base_ckpt, "--base-ckpt")
    specs, refused = drop_refused_rollouts(specs, given_ckpts, skip=args.methods == "all")
    skipped = [*skipped, *refused]
    for task, reason in skipped:
        print(f"skipped {task}: {reason}", file=sys.stderr)
    print(f"sweep {out}: {len(specs)} runs", file=sys.stderr)
    jobs = _jobs(args.jobs) if args.executor == "local" else None
    if args.dry_run:
        return _dry_run(args, specs, skipped, out)
    if args.plugin:  # done runs are skipped without a word unless their plugin file changed
        from bench.sweep import plan

        changed = [r for r in plan(specs, out) if r["state"].startswith("done, but ")]
        if changed:
            print(f"note: {len(changed)} done runs keep the results of an older --plugin file "
                  f"({changed[0]['state'].removeprefix('done, but ')}): give another --out to run the edited "
                  "file (`bench train ... --force` redoes one run)", file=sys.stderr)
    # every run ever asked for in OUT (bench status counts the pending)
    rundir.write_sweep(out, sys.argv[1:], skipped, [s.manifest_entry(out) for s in specs])
    base_ckpts = _prepare_bases(specs, given_ckpts)
    if args.executor == "slurm":
        options = SlurmOptions(partition=args.partition, time_min=args.time_min, cpus=args.cpus_per_run,
                               gpus=args.gpus, mem_gb=args.mem_gb, parallelism=args.array_parallelism,
                               account=args.account, qos=args.qos)
        ids = submit_slurm(specs, out, base_ckpts, options, wait=args.wait)
        print(f"submitted {len(ids)} runs as SLURM jobs {', '.join(ids[:3])}{' ...' if len(ids) > 3 else ''}; "
              f"`bench status {out}` shows progress", file=sys.stderr)
        outcome = {"submitted": ids}
        failed = 0
    else:
        results = LocalPool(jobs).run(specs, out, base_ckpts)
        failed = sum(r.status not in ("done", "skipped") for r in results)
        outcome = {"done": sum(r.status == "done" for r in results), "failed": failed,
                   "skipped": sum(r.status == "skipped" for r in results)}
    summary = {"out": str(out), "runs": len(specs), "skipped": [t for t, _ in skipped], **outcome}
    if args.json:
        _emit_json(summary)
    else:
        print(f"results in {out}: `bench plot {out}` and `bench table {out}`")
    return 1 if failed else 0


def _dry_run(args, specs, skipped, out) -> int:
    """``bench run --dry-run``: the sweep's runs and what each would do; nothing is written or trained."""
    from bench.sweep import plan

    rows = plan(specs, out)
    if args.json:
        _emit_json({"out": str(out), "dry_run": True, "runs": rows, "skipped": [t for t, _ in skipped]})
        return 0
    header = ["task", "method", "variant", "seed", "state", "run directory"]
    cells = [[r["task"], r["method"], r["variant"], str(r["seed"]), r["state"], r["run_dir"]] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header)] if cells else []
    for row in [header, *cells] if cells else []:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
    done = sum(r["state"].startswith("done") and "extends" not in r["state"] for r in rows)
    print(f"dry run: {len(rows)} runs, {done} done already, {len(rows) - done} to run; nothing was trained "
          "(leave out --dry-run to run them)")
    return 0


def _jobs(jobs: int | None) -> int:
    import os

    cores = os.cpu_count() or 1
    if jobs is None:
        return cores
    if jobs < 1:
        raise BenchError(f"--jobs must be >= 1, got {jobs}")
    if jobs > 4 * cores:
        raise BenchError(f"--jobs {jobs} is far above this machine's {cores} cores (at most {4 * cores})")
    return jobs


def _task_paths(items: list[str], flag: str, default: str | None = None) -> dict[str, str]:
    """``TASK=PATH`` items as {task: path}; a bare PATH goes under ``default`` when one is allowed."""
    paths = {}
    for item in items:
        task, sep, path = item.rpartition("=")
        if not sep and default is None:
            raise BenchError(f"{flag} expects TASK=PATH, got {item!r}")
        paths[task if sep else default] = path
    return paths


def _prepare_bases(specs, given: dict[str, str]) -> dict:
    """Train (or find) each base once, before runs start, so parallel runs never train the same one."""
    from bench.bases import obtain_base

    ckpts = {}
    for spec in specs:
        key = (spec.task, spec.base)
        obs_mode = next((o.split("=", 1)[1] for o in reversed(spec.overrides) if o.startswith("obs_mode=")), "state")
        if spec.base and spec.task in given:
            ckpts[key] = given[spec.task]
        elif spec.base and key not in ckpts:
            print(f"base policy {spec.base} for {spec.task} ...", file=sys.stderr)
            result, _ = obtain_base(spec.task, spec.base, spec.profile, demos_path=spec.demos,
                                    file_hint="--demos TASK=PATH", obs_mode=obs_mode)
            ckpts[key] = str(result.checkpoint)
    return ckpts


def cmd_status(args) -> int:
    from pathlib import Path

    import pandas as pd

    from bench.executors import slurm_states
    from bench.results import run_table, sweeps

    found = sweeps(args.results)
    parts = [run_table(sweep).assign(sweep=str(sweep)) for sweep in found]
    if len(found) > 1:  # runs under the root but in no sweep are listed too
        inside = {str(Path(d).resolve()) for part in parts for d in part.run_dir}
        rest = run_table(args.results)
        rest = rest[[str(Path(d).resolve()) not in inside for d in rest.run_dir]]
        parts.append(rest.assign(sweep="(in no sweep)"))
    runs = pd.concat([p for p in parts if not p.empty], ignore_index=True) if any(not p.empty for p in parts) \
        else parts[0]
    if runs.empty:
        raise BenchError(f"no runs under {args.results}")
    held = slurm_states(args.results)  # SLURM knows best whether a run's job is queued or running
    if held:
        runs["status"] = [held.get(Path(d).resolve(), s) if s != "done" else s
                          for d, s in zip(runs.run_dir, runs.status)]
    counts = runs.status.value_counts().to_dict()
    damaged = runs[runs.status == "damaged"]
    if args.json:
        from bench.tables import json_records

        _emit_json({"counts": counts, "runs": json_records(runs)})
        return 0
    for sweep, part in runs.groupby("sweep", sort=False):  # a root of several sweeps: a section each
        if len(found) > 1:
            print(f"\n== {sweep} ==")
        print(part.groupby(["task", "method", "variant"]).status.value_counts().unstack(fill_value=0).to_string())
    print("total: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    for run in runs[runs.status == "failed"].itertuples():
        print(f"failed: {run.run_dir}: {run.error}")
    for run in damaged.itertuples():
        print(f"damaged: {run.error}")
    if len(damaged):
        print(f"{len(damaged)} damaged runs are left out of plots and tables: rerun the sweep command "
              "to repair them (from their checkpoints) or rerun them")
    lost = int(runs.status.isin(["killed", "stale", "interrupted"]).sum())
    if lost:
        print(f"{lost} runs stopped before finishing (killed, stale or interrupted): "
              "rerun the sweep command to resume them from their checkpoints")
    return 0


def cmd_config(args) -> int:
    """Every ``--set`` key of a run with its type, default (the paper's), the profile's value and help."""
    from bench.training import RunConfig, resolve
    from methods.config import describe
    from methods.method import get_method, load_plugin

    for path in args.plugin:
        load_plugin(path)
    chosen = resolve(args.task, args.method, args.base, profile=args.profile, steps=args.steps, overrides=args.set)
    defaults = RunConfig(task=chosen.task, method_name=chosen.method_name, base=chosen.base,
                         base_profile=chosen.base_profile, seed=chosen.seed, method=get_method(args.method).Config())
    rows = [r for r in describe(defaults, chosen) if r["key"].split(".")[0] in ("base_rollout", "engine", "sac", "method")]
    if args.json:
        _emit_json({"task": chosen.task, "method": chosen.method_name, "profile": args.profile, "keys": rows})
        return 0
    cells = [[r["key"], r["type"], repr(r["default"]), repr(r["value"]) if r["value"] != r["default"] else "",
              r["help"]] for r in rows]
    header = ["key", "type", "default (paper)", f"{args.profile}" + (" + --set" if args.set else ""), "help"]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header[:4])]
    for row in [header, *cells]:
        print("  ".join(c.ljust(w) for c, w in zip(row[:4], widths)) + "  " + row[4])
    return 0


def _result_roots(root: str) -> tuple[list, set]:
    """The sweeps under ``root`` (``results.sweeps``) and, beside them, each folder of runs in no
    sweep (``bench quickstart``'s, ``bench train``'s): what a reader expects ``bench plot
    results/`` to show. Returns (roots, those of them that are in no sweep)."""
    from pathlib import Path

    from bench import rundir
    from bench.results import sweeps

    found = sweeps(root)
    if found == [Path(root)]:  # a sweep itself, or no sweep at all: every run under it
        return found, set()
    loose, odd = set(), []
    for run_dir in rundir.find_runs(root):
        if any(s in run_dir.parents for s in found):
            continue
        info = rundir.inspect(run_dir).info
        folder = rundir.layout_root(run_dir, info.get("task"))
        # a folder holding a sweep below it would draw that sweep's runs a second time
        if folder is None or Path(root) not in folder.parents or any(folder in s.parents for s in found):
            odd.append(run_dir)
        else:
            loose.add(folder)
    if odd:
        print(f"note: {len(odd)} runs under {root} are in no sweep nor in a folder of runs (e.g. {odd[0]}), "
              f"so they are left out: `bench plot DIR` / `bench table DIR` on their folder draws them", file=sys.stderr)
    return sorted([*found, *loose]), loose


def cmd_plot(args) -> int:
    from pathlib import Path

    from bench.plots import make_figures
    from bench.results import load_results

    found, loose = _result_roots(args.results)
    paths = []
    for sweep in found:  # a root of several sweeps: each plotted as itself, into its own figures folder
        if len(found) > 1:
            print(f"== {sweep}{' (runs in no sweep)' if sweep in loose else ''} ==", file=sys.stderr)
        out = Path(args.out) / sweep.relative_to(args.results) if args.out and len(found) > 1 else \
            Path(args.out) if args.out else sweep / "figures"
        try:
            table = load_results(sweep, include_unfinished=not args.done)
        except BenchError as error:
            if sweep not in loose:
                raise
            print(f"skipped {sweep}: {error}", file=sys.stderr)  # a bench train still at step 0, say
            continue
        paths += make_figures(table, out, cache_dir=sweep / ".cache", metric=args.metric, reps=args.reps,
                              reference=args.reference)
    if args.json:
        _emit_json({"figures": [str(p) for p in paths]})
    else:
        for path in paths:
            if path.suffix == ".png":
                print(path)
    return 0


def cmd_table(args) -> int:
    from bench.results import load_results
    from bench.tables import (
        curves,
        intervals,
        render,
        render_curves,
        render_intervals,
        render_timing,
        summary,
        timing,
        version_warning,
    )

    if not 0 < args.threshold <= 1:
        raise BenchError(f"--threshold is a success rate in (0, 1], got {args.threshold}")
    views = [v for v in ("curves", "intervals", "timing") if getattr(args, v)]
    if len(views) > 1 and args.format != "markdown":
        raise BenchError(f"--format {args.format} holds one table: give one of --{', --'.join(views)} "
                         "(--format markdown prints each in turn)")
    per_sweep = [v for v in views if v != "timing"] or ([] if views else ["summary"])
    found = _result_roots(args.results)[0] if per_sweep else []
    if len(found) > 1 and args.format != "markdown":
        raise BenchError(f"{args.results} holds {len(found)} sweeps ({', '.join(str(f) for f in found)}): "
                         f"name one for --format {args.format}, or use --format markdown (a section each)")
    for sweep in found:  # a root of several sweeps: one section each
        if len(found) > 1 and args.format == "markdown":
            print(f"\n## {sweep}\n")
        table = load_results(sweep, include_unfinished=not args.done)
        mixed = version_warning(table, sweep)
        if mixed:
            print(mixed, file=sys.stderr)
        for n, view in enumerate(per_sweep):
            if n:
                print()
            if view == "curves":
                print(render_curves(curves(table, metric=args.metric), args.format), end="")
            elif view == "intervals":
                print(render_intervals(intervals(table, metric=args.metric, reference=args.reference,
                                                 threshold=args.threshold, cache_dir=sweep / ".cache",
                                                 last=args.last),
                                       args.format), end="")
            else:
                print(render(summary(table, metric=args.metric, threshold=args.threshold, last=args.last),
                             args.format, args.threshold), end="")
    if args.timing:  # the whole root's done runs, once
        if found:
            print()
        print(render_timing(timing(args.results), args.format), end="")
    return 0


def cmd_reproduce(args) -> int:
    from pathlib import Path

    from bench.reproduce import render, reproduce

    result = reproduce(Path(args.run_dir), steps=args.steps, keep_checkpoints=args.keep_checkpoints,
                       base_checkpoint=args.base_ckpt)
    print(render(result))
    return 1 if result.difference else 0


def cmd_smoothness(args) -> int:
    from pathlib import Path

    from bench.smoothness import smoothness, summarise
    from bench.tables import machine_readable, markdown, ratio_text

    if args.episodes < 1:
        raise BenchError(f"--episodes must be >= 1, got {args.episodes}")
    episodes = smoothness(Path(args.results), args.episodes, base=not args.no_base, rerun=args.rerun,
                          progress=lambda m: print(m, file=sys.stderr, flush=True))
    frame = summarise(episodes)
    if args.json:
        _json_out.write(machine_readable(frame, "json") + "\n")
        return 0
    pretty = frame.assign(success=frame.success.map("{:.2f}".format), first_diff=frame.first_diff.map("{:.4f}".format),
                          jerk=frame.jerk.map("{:.4f}".format), median_jerk=frame.median_jerk.map("{:.4f}".format),
                          jerk_vs_base=ratio_text(frame.jerk_vs_base), median_vs_base=ratio_text(frame.median_vs_base))
    print(markdown(pretty), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from bench.training import PROFILES, base_archs
    from methods.method import all_ablations, list_methods

    base_archs, profiles = base_archs(), list(PROFILES)
    method_names, ablations = [m.name for m in list_methods()], all_ablations()
    parser = _Parser(prog="bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    p = sub.add_parser("list", help="list registered things (tasks, methods)")
    p.add_argument("what", choices=["tasks", "methods"])
    p.add_argument("--plugin", action="append", default=[], metavar="FILE.py", help="import a file that registers methods")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("demos", help="generate or load demonstrations for a task")
    p.add_argument("task", help="task id, e.g. maniskill/StackCube (see `bench list tasks`)")
    p.add_argument("--num", type=int, default=None, help="demos to generate (ManiSkill)")
    p.add_argument("--out", default=None, help="folder for the dataset instead of $BENCH_DATA")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("--seed", type=int, default=0, help="first seed tried (default 0)")
    p.add_argument("--from", dest="from_path", default=None, help="load a local .npz/.h5/.hdf5 file")
    p.add_argument("--minari", default=None, help="load a Minari dataset id, e.g. D4RL/door/human-v2")
    p.add_argument("--force", action="store_true", help="regenerate even if cached")
    p.add_argument("--obs-mode", default="state", choices=["state", "rgb"],
                   help="rgb: re-render the demos as images by replaying them (Adroit)")
    p.add_argument("--replay-seeds", default="0:20000", metavar="A:B",
                   help="with --obs-mode rgb: the resets searched for each demo's first observation")
    p.add_argument("--drop-diverging", action="store_true",
                   help="with --obs-mode rgb: leave out demos whose replay leaves their record (listed)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_demos)

    p = sub.add_parser("train-base", help="train a base policy offline on a task's demonstrations")
    p.add_argument("task", help="task id, e.g. adroit/Door")
    p.add_argument("--arch", required=True, choices=base_archs)
    p.add_argument("--profile", default="quick", choices=["quick", "paper"],
                   help="quick: minutes on a laptop CPU; paper: the paper's steps and batch sizes")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. optim.steps=500 or model.context=20")
    p.add_argument("--demos", default=None, help="a local demonstration file (.npz/.h5/.hdf5)")
    p.add_argument("--minari", default=None, help="a Minari dataset id")
    p.add_argument("--num-demos", type=int, default=None,
                   help="demos to use (generated ManiSkill default: 100 quick, 1000 paper)")
    p.add_argument("--obs-mode", default="state", choices=["state", "rgb"],
                   help="rgb: an image base (camera frames plus the robot's joints) on the demos re-rendered")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="retrain even if this run is stored")
    p.add_argument("--resume-from", default=None, metavar="DIR",
                   help="go on from a partial run of this base copied from another machine (its <key>.partial "
                        "directory; a killed run on this machine resumes without it)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: torch's, all cores); 1 per process when several run at once")
    p.add_argument("--target-success", type=float, default=None,
                   help="report the evaluated checkpoint closest to this success (a weak base)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_train_base)

    p = sub.add_parser("probe-base", help="success of a base policy under action noise and offsets")
    p.add_argument("task", help="task id, e.g. adroit/Door")
    p.add_argument("--ckpt", required=True, help="base checkpoint (bench train-base prints its path)")
    p.add_argument("--arch", default=None, choices=base_archs, help="fail unless the checkpoint is this architecture")
    p.add_argument("--noise", default=None, metavar="S,S,...",
                   help="sigmas of N(0, s) noise on every action dim (default 0.01,0.02,0.05,0.1)")
    p.add_argument("--offsets", default=None, metavar="S,S,...",
                   help="constant offsets on every action dim, each run as +s and -s (default 0.01,0.02,0.05)")
    p.add_argument("--episodes", type=int, default=50, help="fixed-seed episodes per condition (default 50)")
    p.add_argument("--envs", type=int, default=10, help="parallel envs (default 10)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's, all cores)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seeds, base sampling and noise (default 0)")
    p.add_argument("--rollout-mode", default=None, choices=["eval", "dropout"],
                   help="how the base acts: eval, or dropout kept on (BeT); default: the checkpoint's (eval)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_probe_base)

    p = sub.add_parser("train", help="one online run: a method refines a base policy on a task")
    p.add_argument("task", help="task id, e.g. adroit/Door")
    p.add_argument("--method", required=True, help=f"{', '.join(method_names)}, or a plugin's")
    p.add_argument("--base", default="bet", help=f"base architecture ({', '.join(base_archs)}; default bet)")
    p.add_argument("--base-ckpt", default=None, help="use this base checkpoint instead of the stored/trained one")
    p.add_argument("--demos", default=None, help="demonstrations to train the base on, if it must be trained")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default="quick", choices=profiles, help="quick (CPU-sized) or paper (default quick)")
    p.add_argument("--steps", type=int, default=None,
                   help="env steps of training (overrides the profile; more than a done run had extends it)")
    p.add_argument("--obs-mode", default="state", choices=["state", "rgb"],
                   help="rgb: the run sees camera frames through an image base's encoder (--set obs_mode=rgb)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. method.alpha=0.1 or sac.batch_size=256")
    p.add_argument("--out", default=None, help="run directory (default results/train/TASK/METHOD/VARIANT/seed=S)")
    p.add_argument("--plugin", action="append", default=[], metavar="FILE.py", help="import a file that registers methods")
    p.add_argument("--force", action="store_true", help="delete the run directory and start over")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("run", help="a sweep: methods x tasks x seeds (x an ablation grid)")
    p.add_argument("--methods", required=True, help="all, or comma-separated method names")
    p.add_argument("--tasks", required=True, help="all, a suite (maniskill, adroit) or comma-separated task ids")
    p.add_argument("--seeds", default="10", help="N: seeds 0..N-1 (default 10); A-B: seeds A..B; or a list, 0,3,5-9")
    p.add_argument("--base", default="bet", choices=base_archs, help="base architecture for methods that use one (default bet)")
    p.add_argument("--profile", default="quick", choices=profiles)
    p.add_argument("--ablation", default=None, help="an ablation family a method declares: " + ", ".join(
        f"{family} ({', '.join(names)})" for family, names in sorted(ablations.items()))
        + " (with --plugin FILE.py, that file's families are listed too)")
    p.add_argument("--variant", default=None, metavar="NAME",
                   help="name what --set changes (runs go to BASE-NAME, beside the unchanged ones)")
    p.add_argument("--steps", type=int, default=None, help="env steps per run (overrides the profile)")
    p.add_argument("--obs-mode", default="state", choices=["state", "rgb"],
                   help="rgb: runs on camera frames through an image base's encoder (same as --set obs_mode=rgb)")
    p.add_argument("--set", action="append", default=[], metavar="[METHOD:]KEY=VALUE",
                   help="override for every run (with METHOD: for that method's runs only)")
    p.add_argument("--demos", action="append", default=[], metavar="[TASK=]PATH",
                   help="demonstrations for training bases (repeatable; without TASK= for every task)")
    p.add_argument("--base-ckpt", action="append", default=[], metavar="TASK=PATH",
                   help="use this base checkpoint for TASK instead of the stored/trained one (repeatable)")
    p.add_argument("--plugin", action="append", default=[], metavar="FILE.py")
    p.add_argument("--executor", default="local", choices=["local", "slurm"])
    p.add_argument("--jobs", type=int, default=None, help="local: runs at once (default: one per core)")
    p.add_argument("--out", default="results/sweep", help="sweep directory (default results/sweep)")
    p.add_argument("--partition", default=None, help="slurm partition")
    p.add_argument("--time-min", type=int, default=60, help="slurm time limit per job, minutes (requeued on timeout)")
    p.add_argument("--cpus-per-run", type=int, default=2)
    p.add_argument("--gpus", type=int, default=0)
    p.add_argument("--mem-gb", type=int, default=8)
    p.add_argument("--array-parallelism", type=int, default=64)
    p.add_argument("--account", default=None)
    p.add_argument("--qos", default=None)
    p.add_argument("--wait", action="store_true", help="slurm: block until the jobs finish")
    p.add_argument("--dry-run", action="store_true",
                   help="print the sweep's runs (task, method, variant, seed, state, directory) and exit; "
                        "nothing is written or trained")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("config", help="every --set key of a run: type, default (paper), profile value, help")
    p.add_argument("task", help="task id, e.g. adroit/Door")
    p.add_argument("--method", required=True, help=f"{', '.join(method_names)}, or a plugin's")
    p.add_argument("--base", default="bet", choices=base_archs)
    p.add_argument("--profile", default="quick", choices=profiles)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="show the values with these")
    p.add_argument("--plugin", action="append", default=[], metavar="FILE.py")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser("status", help="runs of a sweep: pending / running / done / failed / damaged")
    p.add_argument("results", help="a sweep directory, e.g. results/sweep")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("plot", help="figures of a sweep (PNG and PDF)")
    p.add_argument("results")
    p.add_argument("--out", default=None, help="figure folder (default RESULTS/figures)")
    p.add_argument("--metric", default="success_once", choices=["success_once", "success_at_end"])
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    p.add_argument("--done", action="store_true", help="finished runs only (runs still going are left out)")
    p.add_argument("--reference", default="policy_decorator",
                   help="the method whose probability of improving on the others is drawn (default policy_decorator)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("table", help="summary table of a sweep")
    p.add_argument("results")
    p.add_argument("--format", default="markdown", choices=["markdown", "latex", "csv", "json"])
    p.add_argument("--metric", default="success_once", choices=["success_once", "success_at_end"])
    p.add_argument("--threshold", type=float, default=0.8, help="success for 'steps to reach' (default 0.8)")
    p.add_argument("--curves", action="store_true", help="the mean over seeds at every evaluation step instead of the summary (--curves, "
                        "--intervals and --timing combine: each table in turn)")
    p.add_argument("--done", action="store_true", help="finished runs only (runs still going are left out)")
    p.add_argument("--timing", action="store_true",
                   help="wall-clock seconds per 1k env steps per method, from the done runs' records (time a run "
                        "spent stopped left out)")
    p.add_argument("--last", type=int, default=1,
                   help="a run's final value is the mean of its last K evaluations (default 1: the final one)")
    p.add_argument("--intervals", action="store_true",
                   help="per method, ranked: IQM and mean final success with 95%% stratified-bootstrap CIs, "
                        "P(--reference improves on it), env steps to its step-0 success and to --threshold")
    p.add_argument("--reference", default="policy_decorator",
                   help="the method whose probability of improving on each other is shown (default policy_decorator)")
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("smoothness", help="action smoothness (first difference, jerk) of stored policies")
    p.add_argument("results", help="a results directory; every done run with its checkpoint and base here is rolled out "
                   "and keeps its rollouts in smoothness.json, which serves where the checkpoint is not here "
                   "(runs with neither are named on stderr)")
    p.add_argument("--episodes", type=int, default=50, help="fixed-seed episodes per policy (default 50)")
    p.add_argument("--no-base", action="store_true", help="leave out the base alone")
    p.add_argument("--rerun", action="store_true", help="roll out again where the checkpoint is here, replacing the "
                   "runs' smoothness.json")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_smoothness)

    p = sub.add_parser("reproduce", help="rerun a finished run from its own records and compare its numbers")
    p.add_argument("run_dir", help="a finished run's directory (its config.json, run.json, eval.csv, train.csv)")
    p.add_argument("--steps", type=int, default=None, help="rerun only its first STEPS env steps (default: all)")
    p.add_argument("--base-ckpt", default=None, help="a copy of the run's base elsewhere than its recorded path "
                   "(checked by the sha256 run.json records)")
    p.add_argument("--keep-checkpoints", action="store_true", help="a rerun that matches leaves its checkpoints in "
                   "RUN_DIR (they are not in git; bench smoothness rolls out the final one)")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("quickstart", help="the default job: a Pen base trained, then improved by Policy Decorator")
    p.add_argument("--demos", default=None, help="a local Pen demonstration file instead of the Minari download")
    p.add_argument("--seeds", type=int, default=2, help="online seeds, run in parallel (default 2)")
    p.add_argument("--steps", type=int, default=None, help="env steps per online run (default 80000)")
    p.add_argument("--out", default=None, help="sweep directory (default results/quickstart)")
    p.add_argument("--pipeline", action="store_true",
                   help="the ManiSkill pipeline check instead: StackCube demos, replay, a tiny BeT and sweep")
    p.add_argument("--num", type=int, default=10, help="--pipeline: StackCube demos to generate (default 10)")
    p.add_argument("--workers", type=int, default=None, help="--pipeline: demo generation processes")
    p.set_defaults(func=cmd_quickstart)
    return parser


def _plugin_files(argv: list[str]) -> list[str]:
    """The ``--plugin`` files named in ``argv``, found before parsing so that ``--help`` lists
    the methods and ablation families they register (the parser is built from the registry)."""
    files = []
    for i, arg in enumerate(argv):
        if arg == "--plugin" and i + 1 < len(argv):
            files.append(argv[i + 1])
        elif arg.startswith("--plugin="):
            files.append(arg.split("=", 1)[1])
    return files


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        from methods.method import load_plugin

        with contextlib.redirect_stdout(sys.stderr):  # what a plugin prints must not break --json
            for path in _plugin_files(argv):
                load_plugin(path)
    except BenchError as error:
        print(f"bench: error: {error}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    func: Callable = args.func
    signal.signal(signal.SIGTERM, _terminated)  # SLURM, the local pool: record "interrupted", exit 143
    quiet_stdout = getattr(args, "json", False)
    global _json_out
    _json_out = sys.stdout
    try:
        # With --json, anything a library prints goes to stderr so stdout stays one JSON object.
        with contextlib.redirect_stdout(sys.stderr) if quiet_stdout else contextlib.nullcontext():
            return func(args)
    except EnvironmentProblem as error:
        print(f"bench: error: {error}", file=sys.stderr)
        return 1
    except BenchError as error:
        print(f"bench: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:
        print("bench: interrupted", file=sys.stderr)
        return 143 if "SIGTERM" in str(interrupt) else 130


def _terminated(signum, frame):
    raise KeyboardInterrupt("SIGTERM")


if __name__ == "__main__":
    sys.exit(main())
