"""Sweep expansion, the local pool, the results loader, tables, plots and rliable aggregates."""

from __future__ import annotations

import csv
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.executors import LocalPool
from bench.results import align, load_results, run_table
from bench.rundir import inspect, is_held
from bench.sweep import ablation_points, expand
from bench.tables import curves as curve_table
from bench.tables import render, render_curves, summary
from tasks.errors import BenchError

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from synthetic_results import write_run  # noqa: E402


def test_expansion_is_the_cross_product_with_deterministic_seeds():
    specs, skipped = expand("policy_decorator,residual_rl,base", "adroit/Door,maniskill/StackCube", 3)
    assert len(specs) == 3 * 2 * 3 and not skipped
    assert sorted({s.seed for s in specs}) == [0, 1, 2]
    assert len({s.run_dir("out") for s in specs}) == len(specs)
    again, _ = expand("policy_decorator,residual_rl,base", "adroit/Door,maniskill/StackCube", 3)
    assert again == specs


def test_seed_ranges_and_lists_name_the_same_runs_as_the_count():
    from bench.sweep import parse_seeds

    assert parse_seeds("3") == (0, 1, 2) and parse_seeds("5-7") == (5, 6, 7) and parse_seeds("7-7") == (7,)
    assert parse_seeds("0, 3,5-6,3") == (0, 3, 5, 6)  # a repeat is one run
    ten, _ = expand("policy_decorator", "adroit/Door", 10)
    later, _ = expand("policy_decorator", "adroit/Door", parse_seeds("5-9"))
    assert [s.seed for s in later] == [5, 6, 7, 8, 9] and later == ten[5:]  # a split sweep's runs are the same runs
    for bad, says in (("0", ">= 1"), ("9-5", "backwards"), ("5-", "A-B"), ("two", "A-B"), ("1,,2", "A-B")):
        with pytest.raises(BenchError, match=says):
            parse_seeds(bad)


def test_all_tasks_lists_unavailable_ones_as_skipped():
    specs, skipped = expand("sac", "all", 1)
    skipped_ids = {t for t, _ in skipped}
    assert "maniskill/PushChair" in skipped_ids and all(reason for _, reason in skipped)
    assert "adroit/Door" in {s.task for s in specs}
    assert not skipped_ids & {s.task for s in specs}
    assert {s.base for s in specs} == {None} and {s.variant for s in specs} == {"nobase"}


def test_ablation_grids():
    components = ablation_points("policy_decorator", "components")
    assert len(components) == 8 and len({o for _, o in components}) == 8
    assert len(ablation_points("policy_decorator", "critic_input")) == 3
    assert len(ablation_points("residual_rl", "actor_input")) == 2
    specs, _ = expand("policy_decorator", "adroit/Door", 2, ablation="alpha")
    assert len(specs) == 5 * 2
    assert {s.overrides[-1] for s in specs} == {f"method.alpha={a}" for a in (0.01, 0.03, 0.1, 0.3, 0.5)}
    with pytest.raises(BenchError, match="unknown ablation"):
        ablation_points("policy_decorator", "gamma")
    with pytest.raises(BenchError, match="declared by policy_decorator, not residual_rl"):
        ablation_points("residual_rl", "alpha")
    # an ablation keeps the methods that declare it; METHOD:key=value reaches one method only
    specs, _ = expand("policy_decorator,residual_rl,jsrl", "adroit/Door", 1, ablation="critic_input",
                      overrides=["policy_decorator:method.H=20000", "sac.batch_size=64"])
    assert {s.method for s in specs} == {"policy_decorator", "residual_rl"} and len(specs) == 6
    assert all(("method.H=20000" in s.overrides) == (s.method == "policy_decorator") for s in specs)
    assert all("sac.batch_size=64" in s.overrides for s in specs)
    with pytest.raises(BenchError, match="not one of this sweep's methods"):
        expand("residual_rl", "adroit/Door", 1, overrides=["policy_decorator:method.H=1"])
    with pytest.raises(BenchError, match="did you mean 'jsrl'"):
        expand("jsr", "adroit/Door", 1)


def test_a_named_variant_keeps_changed_runs_apart():
    specs, _ = expand("policy_decorator", "adroit/Door", 2, base="mlp", overrides=["method.mean_penalty=10"],
                      variant="mean_penalty=10")
    assert [s.variant for s in specs] == ["mlp-mean_penalty=10"] * 2 and all("method.mean_penalty=10" in s.overrides for s in specs)
    ablated, _ = expand("policy_decorator", "adroit/Door", 1, base="mlp", ablation="H", variant="x")
    assert ablated[0].variant == "mlp-x-H=0"
    for bad in ("", "a/b", ".."):
        with pytest.raises(BenchError, match="--variant must be"):
            expand("policy_decorator", "adroit/Door", 1, variant=bad)


def test_local_pool_never_runs_more_than_its_bound(tmp_path, monkeypatch):
    """The pool's bound, measured on real subprocesses that record when they run."""
    marks = tmp_path / "marks"
    marks.mkdir()
    script = tmp_path / "fake_train.py"
    script.write_text(
        "import sys, time, json, pathlib\n"
        "out = pathlib.Path(sys.argv[sys.argv.index('--out') + 1]); out.mkdir(parents=True, exist_ok=True)\n"
        f"m = pathlib.Path({str(marks)!r}) / out.parent.name; start = time.time(); time.sleep(0.6)\n"
        "(pathlib.Path(str(m) + out.name)).write_text(f'{start} {time.time()}')\n"
        "(out / 'run.json').write_text(json.dumps({'status': 'done'}))\n"
        "(out / 'config.json').write_text(json.dumps({'config': {'engine': {'total_steps': 1, 'eval_every': 1}}}))\n"
        "(out / 'eval.csv').write_text('env_step,success_once,success_at_end,return,length\\n0,0,0,0,1\\n1,0,0,0,1\\n')\n"
        "(out / 'DONE').write_text('')\n")
    import bench.executors as ex

    monkeypatch.setattr(ex, "_train_command", lambda spec, out, ckpt: [sys.executable, str(script), "--out",
                                                                        str(spec.run_dir(out))])
    specs, _ = expand("base", "adroit/Door", 7)
    outcomes = LocalPool(jobs=3, progress=False).run(specs, tmp_path / "sweep", {})
    assert [o.status for o in outcomes] == ["done"] * 7
    spans = [tuple(map(float, p.read_text().split())) for p in marks.iterdir()]
    assert len(spans) == 7
    for t in np.linspace(min(s for s, _ in spans), max(e for _, e in spans), 200):
        assert sum(s <= t < e for s, e in spans) <= 3
    # a second pass skips what is done
    start = time.time()
    again = LocalPool(jobs=3, progress=False).run(specs, tmp_path / "sweep", {})
    assert all(o.seconds == 0 for o in again) and time.time() - start < 1.0


def _strict_json(text: str):
    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")
    return json.loads(text, parse_constant=refuse)


def _synthetic(root: Path, methods=("policy_decorator", "residual_rl"), seeds=3, steps=(0, 100, 200, 300)):
    curves = {}
    for t, task in enumerate(["adroit/Door", "maniskill/StackCube"]):
        for m, method in enumerate(methods):
            for seed in range(seeds):
                curve = np.round([0.4, 0.5 + 0.1 * m, 0.6 + 0.1 * m, 0.7 + 0.1 * m + 0.01 * seed], 3)[:len(steps)]
                curves[(task, method, seed)] = curve
                write_run(root / task / method / "bet" / f"seed={seed}", task, method, seed, curve, np.array(steps))
    return curves


def test_tables_contain_the_known_numbers(tmp_path):
    curves = _synthetic(tmp_path)
    frame = summary(load_results(tmp_path))
    row = frame[(frame.task == "adroit/Door") & (frame.method == "residual_rl")].iloc[0]
    finals = [curves[("adroit/Door", "residual_rl", s)][-1] for s in range(3)]
    assert row.seeds == 3 and row.base == pytest.approx(0.4)
    assert row.final_mean == pytest.approx(np.mean(finals)) and row.final_std == pytest.approx(np.std(finals, ddof=1))
    mean_curve = np.mean([curves[("adroit/Door", "residual_rl", s)] for s in range(3)], 0)
    assert row.slope_per_10k == pytest.approx(np.polyfit([100, 200, 300], mean_curve[-3:], 1)[0] * 10_000)
    assert row.best == pytest.approx(np.mean(finals))
    expected_auc = np.mean([np.trapz(curves[("adroit/Door", "residual_rl", s)], [0, 100, 200, 300]) / 300
                            for s in range(3)])
    assert row.auc == pytest.approx(expected_auc)
    assert row["steps_to_0.8"] == 300 and row.reached == 3  # every seed reaches 0.8 at the last step
    md = render(frame, "markdown")
    assert "0.40 -> 0.81 ± 0.01" in md and md.count("\n") == 2 + len(frame)
    assert "\\pm" in render(frame, "latex")
    assert _strict_json(render(frame, "json"))[0]["seeds"] == 3
    assert {row["method"]: row["steps_to_0.8"] for row in _strict_json(render(frame, "json"))}["policy_decorator"] is None
    assert render(frame, "csv").splitlines()[0].startswith("task,method,variant,seeds")


def test_the_final_value_can_be_the_mean_of_the_last_evaluations(tmp_path):
    curves = _synthetic(tmp_path)
    frame = summary(load_results(tmp_path), last=2)
    row = frame[(frame.task == "adroit/Door") & (frame.method == "residual_rl")].iloc[0]
    lasts = [np.mean(curves[("adroit/Door", "residual_rl", s)][-2:]) for s in range(3)]
    assert row.final_mean == pytest.approx(np.mean(lasts)) and row.final_std == pytest.approx(np.std(lasts, ddof=1))
    assert "base -> mean of last 2" in render(frame, "markdown").splitlines()[0]
    assert summary(load_results(tmp_path), last=99).iloc[0].final_of == 4  # at most every evaluation
    with pytest.raises(BenchError, match="--last"):
        summary(load_results(tmp_path), last=0)


def test_curve_table_is_the_seed_mean_at_every_evaluation(tmp_path):
    curves = _synthetic(tmp_path)
    frame = curve_table(load_results(tmp_path))
    row = frame[(frame.task == "maniskill/StackCube") & (frame.method == "policy_decorator")].iloc[0]
    expected = np.mean([curves[("maniskill/StackCube", "policy_decorator", s)] for s in range(3)], axis=0)
    assert row.seeds == 3 and [row[step] for step in (0, 100, 200, 300)] == pytest.approx(expected, abs=1e-3)
    md = render_curves(frame, "markdown")
    assert md.splitlines()[0] == "| task | method | variant | n | 0 | 100 | 200 | 300 |"
    assert f"| 3 | 0.40 | 0.50 | 0.60 | {expected[-1]:.2f} |" in md and md.count("\n") == 2 + len(frame)
    assert _strict_json(render_curves(frame, "json"))[0]["300"] == pytest.approx(0.71)


def test_loader_truncates_uneven_grids_and_says_so(tmp_path):
    _synthetic(tmp_path)
    # seed 3 of one cell stopped early (a running or crashed run)
    write_run(tmp_path / "adroit/Door/policy_decorator/bet/seed=3", "adroit/Door", "policy_decorator", 3,
              np.array([0.4, 0.5]), np.array([0, 100]), status="running")
    messages = []
    curves = align(load_results(tmp_path), warn=lambda msg, **_: messages.append(msg))
    door = curves.xs(("adroit/Door", "policy_decorator"), level=["task", "method"]).dropna(axis=1)
    assert list(door.columns) == [0, 100] and len(door) == 4
    assert any("truncated to the 2 evaluation steps" in m and "[3]" in m for m in messages)
    assert any("different seed sets" in m for m in messages)
    assert set(run_table(tmp_path).status) == {"done", "running"}
    old = time.time() - 2 * 3600  # a running run whose files stopped changing long ago was killed
    for f in (tmp_path / "adroit/Door/policy_decorator/bet/seed=3").iterdir():
        os.utime(f, (old, old))
    assert "stale" in set(run_table(tmp_path).status)
    # on this host the run's lock is checked: a process holding it is running, a killed one released it
    run_dir = tmp_path / "adroit/Door/policy_decorator/bet/seed=3"
    info_path = run_dir / "run.json"
    info_path.write_text(json.dumps({**json.loads(info_path.read_text()), "provenance": {"host": socket.gethostname()}}))
    assert set(run_table(tmp_path).status) == {"done", "killed"}
    proc = subprocess.Popen([sys.executable, "-c", "import sys, time; from bench.rundir import RunLock; "
                             "lock = RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(60)",
                             str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    assert set(run_table(tmp_path).status) == {"done", "running"}
    assert is_held(run_dir)  # a sweep started now would not run it a second time
    proc.kill()
    proc.wait()
    assert set(run_table(tmp_path).status) == {"done", "killed"} and not is_held(run_dir)


def test_empty_or_partial_results_give_a_clear_message(tmp_path):
    def bench(*args):
        return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True)

    for command in ("plot", "table", "status"):
        out = bench(command, str(tmp_path / "missing"))
        assert out.returncode == 2 and "not found" in out.stderr and "Traceback" not in out.stderr
    (tmp_path / "empty").mkdir()
    out = bench("table", str(tmp_path / "empty"))
    assert out.returncode == 2 and "no runs under" in out.stderr
    run = tmp_path / "partial" / "adroit/Door" / "jsrl" / "bet" / "seed=0"
    run.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"task": "adroit/Door", "method": "jsrl", "seed": 0, "status": "running"}))
    out = bench("plot", str(tmp_path / "partial"))
    assert out.returncode == 2 and "none has evaluated" in out.stderr
    assert (inspect(run).status, inspect(run).error) == ("running", None)  # another host's (none named), fresh
    # runs the sweep asked for but that have not started are counted as pending
    specs, _ = expand("jsrl", "adroit/Door", 2)
    (tmp_path / "partial" / "sweep.json").write_text(json.dumps({"runs": [s.train_args(tmp_path / "partial")
                                                                          for s in specs]}))
    table = run_table(tmp_path / "partial").set_index("seed")
    assert table.status.to_dict() == {0: "running", 1: "pending"}


def test_plots_have_one_panel_per_task_and_are_written(tmp_path):
    from bench.plots import build_curves, make_figures

    _synthetic(tmp_path / "r", methods=("policy_decorator", "residual_rl", "jsrl"))
    table = load_results(tmp_path / "r")
    fig = build_curves(align(table, warn=lambda *a, **k: None))
    assert sum(ax.axison for ax in fig.axes) == 2
    paths = make_figures(table, tmp_path / "fig", cache_dir=tmp_path / "cache", reps=200,
                         warn=lambda *a, **k: None)
    names = {p.name for p in paths}
    for stem in ("curves", "final", "aggregate", "aggregate_adroit", "aggregate_maniskill", "iqm_curve", "profile",
                 "improvement"):
        assert {f"{stem}.png", f"{stem}.pdf"} <= names
    assert all(p.stat().st_size > 1000 for p in paths)
    # another reference method: its improvement figure; a method not in the results: none
    jsrl = make_figures(table, tmp_path / "fig_jsrl", cache_dir=tmp_path / "cache", reps=200,
                        warn=lambda *a, **k: None, reference="jsrl")
    assert "improvement.png" in {p.name for p in jsrl}
    none = make_figures(table, tmp_path / "fig_none", cache_dir=tmp_path / "cache", reps=200,
                        warn=lambda *a, **k: None, reference="rlpd")
    assert "improvement.png" not in {p.name for p in none}


def test_rliable_intervals_are_reproducible_and_cached(tmp_path):
    from bench import aggregate

    rng = np.random.default_rng(1)
    scores = {"a": rng.random((5, 3)), "b": rng.random((5, 3))}
    first = aggregate.interval_estimates(scores, reps=300, cache_dir=None)
    np.random.seed(123)  # whatever the global state, the same inputs give the same CIs
    second = aggregate.interval_estimates(scores, reps=300, cache_dir=None)
    for name in scores:
        assert np.array_equal(first["ci"][name], second["ci"][name])
        assert (first["ci"][name][1] - first["ci"][name][0] > 0).all()  # not a zero-width (swapped-axes) CI
    cached = aggregate.interval_estimates(scores, reps=300, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("rliable_*.pkl"))) == 2  # one per algorithm
    again = aggregate.interval_estimates(scores, reps=300, cache_dir=tmp_path)
    assert np.array_equal(cached["ci"]["a"], again["ci"]["a"])
    # an algorithm's CI is its own: another gaining seeds, or a new one joining, leaves it as it was
    grown = {"c": rng.random((4, 3)), "a": rng.random((9, 3)), "b": scores["b"]}
    for cache in (None, tmp_path):
        assert np.array_equal(aggregate.interval_estimates(grown, reps=300, cache_dir=cache)["ci"]["b"], first["ci"]["b"])
    with pytest.raises(BenchError, match="must be \\(runs, tasks\\)"):
        aggregate.interval_estimates({"a": rng.random(5)}, reps=10)


def test_alpha_and_H_ablations_are_curves_per_value_and_components_are_bars(tmp_path):
    from bench.plots import build_ablations
    from methods.plugins.policy_decorator import ALPHA_GRID, H_GRID

    steps = np.array([0, 100, 200])
    variants = ([f"bet-{suffix}" for kind in ("alpha", "H", "components")
                 for suffix, _ in ablation_points("policy_decorator", kind)]
                + ["bet"])
    for task in ("adroit/Door", "maniskill/StackCube"):
        for v, variant in enumerate(variants):
            for seed in range(2):
                write_run(tmp_path / task / "policy_decorator" / variant / f"seed={seed}", task,
                          "policy_decorator", seed, np.array([0.4, 0.5, 0.4 + 0.01 * v]), steps)
    grid = [f"bet-{suffix}" for suffix, _ in ablation_points("policy_decorator", "alpha_H")]
    for i, variant in enumerate(grid):  # the 2-D grid: final success i / 100 at point i
        for seed in range(2):
            write_run(tmp_path / "adroit/Door/policy_decorator" / variant / f"seed={seed}", "adroit/Door",
                      "policy_decorator", seed, np.array([0.4, 0.5, i / 100]), steps)
    figures = dict(build_ablations(align(load_results(tmp_path), warn=lambda *a, **k: None)))
    assert set(figures) == {"ablation_alpha", "ablation_H", "ablation", "ablation_H_alpha"}
    heat = figures["ablation_H_alpha"].axes[0]  # adroit/Door: rows alpha, columns H
    cells = np.asarray(heat.images[0].get_array())
    assert cells.shape == (len(ALPHA_GRID), len(H_GRID))
    assert np.allclose(cells, np.arange(25).reshape(5, 5) / 100)  # alpha-major, as the grid was written
    assert sum("n=2" in t.get_text() for t in heat.texts) == 25
    alpha = figures["ablation_alpha"]
    assert sum(ax.axison for ax in alpha.axes) == 2  # one panel per task
    labels = alpha.axes[0].get_legend_handles_labels()[1]
    assert labels == [f"α = {a:g}" for a in ALPHA_GRID] + ["base policy (step 0)"]  # ordered by value
    h_labels = figures["ablation_H"].axes[0].get_legend_handles_labels()[1]
    assert h_labels[:len(H_GRID)] == ["H = 0", "H = 30k", "H = 100k", "H = 300k", "H = 1M"]
    bars = figures["ablation"].axes[0].get_legend_handles_labels()[1]
    assert len(set(bars)) == 8  # the 8 component combinations only, each named by what it enables
    assert {"policy_decorator: no component", "policy_decorator: residual + progressive + bounded"} <= set(bars)


def test_aggregates_match_rliable():
    """Our vectorised bootstrap against rliable's own functions: same point estimates, CIs equal
    up to bootstrap noise (different random draws)."""
    from rliable import library as rly
    from rliable import metrics

    from bench import aggregate

    rng = np.random.default_rng(2)
    final = {"policy_decorator": rng.random((6, 4)).round(1), "other": (0.8 * rng.random((5, 4))).round(1)}
    curves = {"policy_decorator": rng.random((6, 4, 3))}

    def close(ours, theirs, tol):
        assert np.shape(ours) == np.shape(theirs)
        assert np.abs(np.asarray(ours) - np.asarray(theirs)).max() < tol

    def rliable(scores, func):
        np.random.seed(0)
        return rly.get_interval_estimates(scores, func, reps=2000)

    ours = aggregate.interval_estimates(final, reps=2000)
    funcs = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x),  # noqa: E731
                                metrics.aggregate_median(x), metrics.aggregate_optimality_gap(x)])
    point, ci = rliable(final, funcs)
    for name in final:
        close(ours["point"][name], point[name], 1e-12)
        close(ours["ci"][name], ci[name], 0.04)

    ours = aggregate.iqm_curve(curves, reps=2000)
    point, ci = rliable(curves, lambda x: np.array([metrics.aggregate_iqm(x[..., k]) for k in range(3)]))
    close(ours["point"]["policy_decorator"], point["policy_decorator"], 1e-12)
    close(ours["ci"]["policy_decorator"], ci["policy_decorator"], 0.05)

    ours = aggregate.performance_profile(final, reps=2000)
    np.random.seed(0)
    profiles, cis = rly.create_performance_profile(final, ours["taus"], reps=2000)
    for name in final:
        close(ours["profiles"][name], profiles[name], 1e-12)
        close(ours["ci"][name], cis[name], 0.06)

    ours = aggregate.probability_of_improvement(final, "policy_decorator", reps=2000)
    point, ci = rliable({"p": (final["policy_decorator"], final["other"])}, metrics.probability_of_improvement)
    assert ours["point"]["policy_decorator,other"] == pytest.approx(point["p"])  # ties count one half
    close(ours["ci"]["policy_decorator,other"], ci["p"], 0.04)


@pytest.mark.slow
def test_a_sweep_killed_mid_way_finishes_on_rerun_with_no_run_lost_or_repeated(tmp_path):
    """kill -9 of the whole `bench run` process group while one run is done and another is
    part-way past a checkpoint; the same command again finishes everything, redoing nothing."""
    tiny = ["sac.hidden=[32,32]", "sac.batch_size=64", "sac.learning_starts=200", "sac.training_freq=16",
            "engine.num_envs=2", "engine.eval_envs=2", "engine.eval_episodes=2", "engine.eval_every=500",
            "engine.checkpoint_every=500", "engine.log_every=500"]
    out = tmp_path / "sweep"
    command = [sys.executable, "-m", "bench.cli", "run", "--methods", "sac", "--tasks", "adroit/Door", "--seeds", "3",
               "--steps", "1500", *[x for o in tiny for x in ("--set", o)], "--jobs", "2", "--out", str(out)]
    runs = [out / "adroit/Door/sac/nobase" / f"seed={s}" for s in range(3)]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    def done(r):
        return (r / "DONE").exists()

    while not (any(done(r) for r in runs) and any((r / "checkpoints/last.pt").exists() and not done(r)
                                                  for r in runs)):
        assert time.time() < deadline, "never one run done while another was part-way"
        time.sleep(0.02)
    os.killpg(proc.pid, 9)
    proc.wait()
    while any(is_held(r) for r in runs):  # the killed `bench train` children exit (and drop their locks)
        assert time.time() < deadline
        time.sleep(0.01)
    finished = {r: (r / "DONE").stat().st_mtime for r in runs if (r / "DONE").exists()}
    assert 1 <= len(finished) < 3, "kill before the sweep ended"
    assert run_table(out).status.value_counts().get("killed", 0) >= 1  # the partial ones, seen as killed
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 0, rerun.stderr
    for run in runs:
        assert (run / "DONE").exists()
        steps = [int(float(r["env_step"])) for r in csv.DictReader(open(run / "eval.csv"))]
        assert steps == [0, 500, 1000, 1500]  # no evaluation lost or repeated
    for run, mtime in finished.items():
        assert (run / "DONE").stat().st_mtime == mtime  # not run again
        assert json.loads((run / "run.json").read_text())["resumes"] == 0
    assert json.loads(subprocess.run([sys.executable, "-m", "bench.cli", "status", str(out), "--json"],
                                     capture_output=True, text=True).stdout)["counts"] == {"done": 3}


def test_a_sweep_asked_for_more_steps_extends_its_done_runs(tmp_path):
    """`bench run --steps` larger than a finished sweep's runs extends them from their last
    checkpoint (as `bench train` does) instead of reporting them done."""
    tiny = ["sac.hidden=[32,32]", "sac.batch_size=32", "sac.learning_starts=100", "sac.training_freq=16",
            "engine.num_envs=2", "engine.eval_envs=2", "engine.eval_episodes=2", "engine.eval_every=300",
            "engine.checkpoint_every=300", "engine.log_every=300"]
    out = tmp_path / "sweep"
    run = out / "adroit/Pen/sac/nobase/seed=0"
    for steps, grid in ((300, [0, 300]), (600, [0, 300, 600])):
        specs, _ = expand("sac", "adroit/Pen", 1, steps=steps, overrides=tiny)
        assert [o.status for o in LocalPool(1, progress=False).run(specs, out, {})] == ["done"]
        assert [int(float(r["env_step"])) for r in csv.DictReader(open(run / "eval.csv"))] == grid
    info = json.loads((run / "run.json").read_text())
    assert [(e["from"], e["to"]) for e in info["extensions"]] == [(300, 600)]
    specs, _ = expand("sac", "adroit/Pen", 1, steps=300, overrides=tiny)  # fewer steps: nothing to do
    assert [o.status for o in LocalPool(1, progress=False).run(specs, out, {})] == ["done"]


def test_a_local_sweep_logs_each_running_runs_progress_from_its_own_records(tmp_path, capsys):
    tiny = ["sac.hidden=[32,32]", "sac.batch_size=32", "sac.learning_starts=100", "sac.training_freq=16",
            "engine.num_envs=2", "engine.eval_envs=2", "engine.eval_episodes=2", "engine.eval_every=400",
            "engine.checkpoint_every=400", "engine.log_every=100"]
    specs, _ = expand("sac", "adroit/Pen", 1, steps=1600, overrides=tiny)
    assert [o.status for o in LocalPool(1, progress=False, log_every=0.5).run(specs, tmp_path / "s", {})] == ["done"]
    lines = [line for line in capsys.readouterr().err.splitlines() if " | sac seed=0: " in line]
    assert lines, "no progress line while the run went on"
    steps = [int(line.split(" | sac seed=0: ")[1].split("/")[0].replace(",", "")) for line in lines]
    assert steps == sorted(steps) and steps[-1] > 0 and all("/1,600" in line for line in lines)
    assert any(", success " in line and ", ETA " in line for line in lines)  # after its first evaluation and log


def test_runs_of_two_sweeps_that_share_keys_but_not_configs_never_share_a_row(tmp_path, capsys):
    steps = np.array([0, 100, 200])
    for sweep, lr, final in (("quick", 3e-4, 0.9), ("study", 1e-4, 0.5)):
        for seed in range(2):
            run = tmp_path / sweep / "adroit/Door/policy_decorator/bet" / f"seed={seed}"
            write_run(run, "adroit/Door", "policy_decorator", seed, np.array([0.4, 0.6, final]), steps)
            config = json.loads((run / "config.json").read_text())
            config["config"].update(method_name="policy_decorator", seed=seed, sac={"actor_lr": lr})
            (run / "config.json").write_text(json.dumps(config))
    frame = summary(load_results(tmp_path))
    assert len(frame) == 2 and set(frame.seeds) == {2}
    assert sorted(frame.final_mean.round(2)) == [0.5, 0.9]  # not their mean over 4 "seeds"
    assert all(v.startswith("bet@") for v in frame.variant)
    assert "runs of 2 different configs, kept apart as bet@" in capsys.readouterr().err
    one = summary(load_results(tmp_path / "study"))  # one sweep alone keeps its plain variant name
    assert list(one.variant) == ["bet"] and list(one.seeds) == [2]


def test_a_run_recorded_before_an_option_existed_shares_a_row_with_one_at_its_default(tmp_path, capsys):
    steps = np.array([0, 100, 200])
    for seed, extra in ((0, {}), (1, {"obs_mode": "state"})):  # obs_mode came later; "state" is its default
        run = tmp_path / "adroit/Door/policy_decorator/bet" / f"seed={seed}"
        write_run(run, "adroit/Door", "policy_decorator", seed, np.array([0.4, 0.6, 0.8]), steps)
        config = json.loads((run / "config.json").read_text())
        config["config"].update(method_name="policy_decorator", seed=seed, **extra)
        (run / "config.json").write_text(json.dumps(config))
    frame = summary(load_results(tmp_path))
    assert list(frame.variant) == ["bet"] and list(frame.seeds) == [2]
    assert "different configs" not in capsys.readouterr().err


def test_the_timing_table_is_seconds_per_1k_env_steps_from_the_runs_records(tmp_path):
    from bench.tables import render_timing, timing

    steps = np.array([0, 100, 200])
    for method, walls in (("policy_decorator", (10.0, 14.0)), ("sac_finetune", (30.0, 30.0))):
        for seed, wall in enumerate(walls):
            run = tmp_path / "adroit/Pen" / method / "mlp" / f"seed={seed}"
            write_run(run, "adroit/Pen", method, seed, np.array([0.5, 0.6, 0.7]), steps)
            info = json.loads((run / "run.json").read_text())
            info.update(summary={"env_steps": 2000, "wall_time": wall, "env_steps_per_s": 150.0,
                                 "seconds": {"collect": 2.0, "update": wall - 4.0, "eval": 2.0}},
                        provenance={"cpu": "Test CPU"})
            (run / "run.json").write_text(json.dumps(info))
    frame = timing(tmp_path)
    pd_row = frame[frame.method == "policy_decorator"].iloc[0]
    assert pd_row.seeds == 2 and pd_row.s_per_1k == pytest.approx(6.0) and pd_row.s_per_1k_std == pytest.approx(np.std([5.0, 7.0], ddof=1))
    assert pd_row.update_per_1k == pytest.approx(4.0) and pd_row.cpu == "Test CPU"
    assert frame[frame.method == "sac_finetune"].iloc[0].vs_policy_decorator == pytest.approx(2.5)
    text = render_timing(frame, "markdown")
    assert "| 6.0 ± 1.4 | 1.00x |" in text and "| 15.0 ± 0.0 | 2.50x |" in text
    other = tmp_path / "adroit/Door/sac_finetune/mlp/seed=0"  # a task without policy_decorator: no ratio
    shutil.copytree(tmp_path / "adroit/Pen/sac_finetune/mlp/seed=0", other)
    info = json.loads((other / "run.json").read_text())
    (other / "run.json").write_text(json.dumps({**info, "task": "adroit/Door"}))
    rows = json.loads(render_timing(timing(tmp_path), "json"))
    assert [r["vs_policy_decorator"] for r in rows if r["task"] == "adroit/Door"] == [None]


def _timed_log(run, stopped: float):
    """A run's train.csv of 10 windows of 200 env steps (collect 0.5 s, update 1 s, an evaluation
    of 2 s in windows 0 and 5, 0.1 s of the rest; window 2 three times slower in updating, as a
    busy machine makes it), with ``stopped`` seconds more in window 7's updates; and its summary."""
    clocks, wall, rows = dict.fromkeys(("collect", "update", "eval"), 0.0), 0.0, ["env_step,wall_time,key,value"]
    for w in range(10):
        spent = {"collect": 0.5, "update": 3.0 if w == 2 else 1.0, "eval": 2.0 if w in (0, 5) else 0.0}
        spent["update"] += stopped if w == 7 else 0.0
        for k in clocks:
            clocks[k] += spent[k]
        wall += sum(spent.values()) + 0.1
        rows += [f"{200 * (w + 1)},{wall},sps,1.0"] + [f"{200 * (w + 1)},{wall},{k}_seconds,{v}" for k, v in clocks.items()]
    (run / "train.csv").write_text("\n".join(rows) + "\n")
    info = json.loads((run / "run.json").read_text())
    info.update(summary={"env_steps": 2000, "wall_time": wall, "env_steps_per_s": 2000 / (clocks["collect"] + clocks["update"]),
                         "seconds": clocks}, provenance={"cpu": "Test CPU"})
    (run / "run.json").write_text(json.dumps(info))


def test_the_time_a_run_spent_stopped_is_left_out_of_the_timing_table(tmp_path):
    from bench.tables import paused_seconds, render_timing, timing

    for seed, stopped in ((0, 300.0), (1, 0.0)):
        run = tmp_path / "adroit/Pen/policy_decorator/mlp" / f"seed={seed}"
        write_run(run, "adroit/Pen", "policy_decorator", seed, np.array([0.5, 0.6, 0.7]), np.array([0, 100, 200]))
        _timed_log(run, stopped)
    assert paused_seconds(tmp_path / "adroit/Pen/policy_decorator/mlp/seed=0/train.csv") == pytest.approx({"update": 300.0})
    assert paused_seconds(tmp_path / "adroit/Pen/policy_decorator/mlp/seed=1/train.csv") == {}  # 3x slower is a busy machine
    row = timing(tmp_path).iloc[0]
    assert row.s_per_1k == pytest.approx((5 + 12 + 4 + 1) / 2) and row.s_per_1k_std == pytest.approx(0.0)
    assert row.update_per_1k == pytest.approx(6.0) and row.loop_sps == pytest.approx(2000 / 17)
    assert row.paused_runs == 1 and "300 s in 1/2" in render_timing(timing(tmp_path), "markdown")


def test_table_views_combine_in_markdown_and_one_is_asked_for_elsewhere(tmp_path):
    for method in ("policy_decorator", "residual_rl"):
        for seed in range(2):
            run = tmp_path / "adroit/Pen" / method / "mlp" / f"seed={seed}"
            write_run(run, "adroit/Pen", method, seed, np.array([0.5, 0.6, 0.7 + 0.1 * seed]), np.array([0, 100, 200]))
            _timed_log(run, 0.0)
    table = [sys.executable, "-m", "bench.cli", "table", str(tmp_path), "--done"]
    both = subprocess.run([*table, "--intervals", "--timing"], capture_output=True, text=True)
    assert both.returncode == 0, both.stderr
    ranking, timing = both.stdout.find("| rank | algorithm |"), both.stdout.find("| s / 1k env steps |")
    assert 0 <= ranking < timing  # each table, in turn
    one = subprocess.run([*table, "--intervals", "--timing", "--format", "json"], capture_output=True, text=True)
    assert one.returncode == 2 and "holds one table: give one of --intervals, --timing" in one.stderr
    assert "Traceback" not in one.stderr


def test_a_root_of_several_sweeps_is_tabled_and_plotted_one_sweep_at_a_time(tmp_path):
    from bench import rundir

    steps = np.array([0, 100, 200])
    for sweep, final in (("quick", 0.9), ("study", 0.5)):
        for seed in range(2):
            write_run(tmp_path / sweep / "adroit/Door/policy_decorator/bet" / f"seed={seed}", "adroit/Door",
                      "policy_decorator", seed, np.array([0.4, 0.6, final]), steps)
        rundir.write_sweep(tmp_path / sweep, ["run"], [], [])
    table = subprocess.run([sys.executable, "-m", "bench.cli", "table", str(tmp_path)], capture_output=True, text=True)
    assert table.returncode == 0, table.stderr
    sections = table.stdout.split("## ")[1:]
    assert [s.splitlines()[0] for s in sections] == [str(tmp_path / "quick"), str(tmp_path / "study")]
    assert "0.40 -> 0.90" in sections[0] and "0.40 -> 0.50" in sections[1]
    bad = subprocess.run([sys.executable, "-m", "bench.cli", "table", str(tmp_path), "--format", "json"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "holds 2 sweeps" in bad.stderr
    plot = subprocess.run([sys.executable, "-m", "bench.cli", "plot", str(tmp_path), "--reps", "50"],
                          capture_output=True, text=True)
    assert plot.returncode == 0, plot.stderr[-1500:]
    assert (tmp_path / "quick" / "figures" / "curves.png").exists() and (tmp_path / "study" / "figures" / "curves.png").exists()
    # status: a section per sweep, and runs in no sweep still counted
    write_run(tmp_path / "loose/adroit/Door/jsrl/bet/seed=0", "adroit/Door", "jsrl", 0, np.array([0.4, 0.5, 0.6]),
              steps)
    status = subprocess.run([sys.executable, "-m", "bench.cli", "status", str(tmp_path)], capture_output=True, text=True)
    assert status.returncode == 0, status.stderr
    headers = [line for line in status.stdout.splitlines() if line.startswith("== ")]
    assert headers == [f"== {tmp_path / 'quick'} ==", f"== {tmp_path / 'study'} ==", "== (in no sweep) =="]
    assert "total: 5 done" in status.stdout


def test_the_intervals_table_ranks_iqm_with_cis_improvement_and_sample_efficiency(tmp_path):
    import scipy.stats

    from bench.tables import intervals, render_intervals

    curves = _synthetic(tmp_path)
    frame = intervals(load_results(tmp_path), reps=200, cache_dir=tmp_path / ".cache")
    assert list(frame.algorithm) == ["residual_rl", "policy_decorator"]  # ranked by IQM
    rows = frame.set_index("algorithm")
    for method in ("residual_rl", "policy_decorator"):
        finals = [c[-1] for (task, m, seed), c in curves.items() if m == method]  # 2 tasks x 3 seeds
        row = rows.loc[method]
        assert row.runs == 3 and row.tasks == 2
        assert row.iqm == pytest.approx(scipy.stats.trim_mean(finals, 0.25))
        assert row["mean"] == pytest.approx(np.mean(finals))
        assert row.iqm_low <= row.iqm <= row.iqm_high and row.mean_low <= row["mean"] <= row.mean_high
        assert row.steps_to_base == 100 and row.reached_base == 6  # both pass their 0.4 start at the first step
    assert rows.loc["residual_rl", "p_improvement"] == 0.0  # every residual_rl final beats every PD final
    assert np.isnan(rows.loc["policy_decorator", "p_improvement"])  # the reference itself
    assert rows.loc["residual_rl", "steps_to_0.8"] == 300 and rows.loc["residual_rl", "reached_threshold"] == 6
    assert np.isnan(rows.loc["policy_decorator", "steps_to_0.8"]) and rows.loc["policy_decorator", "reached_threshold"] == 0
    md = render_intervals(frame, "markdown")
    assert "P(policy_decorator > it) [95% CI]" in md and "0.00 [0.00, 0.00]" in md and "never (0/6)" in md
    assert md.splitlines()[2].startswith("| 1 | residual_rl | 6 |")
    reference = _strict_json(render_intervals(frame, "json"))[1]  # NaN (none) is null, as JSON has no NaN
    assert reference["algorithm"] == "policy_decorator" and reference["p_improvement"] is None
    assert reference["steps_to_0.8"] is None


def test_the_intervals_table_ranks_by_the_mean_of_each_runs_last_evaluations_when_asked(tmp_path):
    import scipy.stats

    from bench.tables import intervals, render_intervals

    curves = _synthetic(tmp_path)
    frame = intervals(load_results(tmp_path), reps=200, cache_dir=tmp_path / ".cache", last=2).set_index("algorithm")
    for method in ("residual_rl", "policy_decorator"):
        last_two = [np.mean(c[-2:]) for (task, m, seed), c in curves.items() if m == method]
        assert frame.loc[method, "iqm"] == pytest.approx(scipy.stats.trim_mean(last_two, 0.25))
        assert frame.loc[method, "mean"] == pytest.approx(np.mean(last_two))
    md = render_intervals(intervals(load_results(tmp_path), reps=200, last=2), "markdown")
    assert "IQM of last 2 [95% CI]" in md and "mean of last 2 [95% CI]" in md
    assert "IQM [95% CI]" in render_intervals(intervals(load_results(tmp_path), reps=200), "markdown")
    with pytest.raises(BenchError, match="--last must be >= 1"):
        intervals(load_results(tmp_path), reps=200, last=0)


def test_a_curve_band_stays_within_zero_and_one_where_seeds_split(tmp_path):
    from bench.plots import build_curves

    steps = np.array([0, 100, 200])
    for seed, curve in enumerate([[0.5, 1.0, 0.0], [0.5, 0.0, 1.0]]):  # mean 0.5, sd 0.71 at 100 and 200
        write_run(tmp_path / "adroit/Door/policy_decorator/bet" / f"seed={seed}", "adroit/Door", "policy_decorator",
                  seed, np.array(curve), steps)
    fig = build_curves(align(load_results(tmp_path), warn=lambda *a, **k: None))
    (band,) = fig.axes[0].collections
    ys = np.concatenate([path.vertices[:, 1] for path in band.get_paths()])
    assert ys.min() == pytest.approx(0.0) and ys.max() == pytest.approx(1.0)


def test_a_curve_figure_names_off_variant_methods_draws_no_second_base_line_and_repeats_no_colour(tmp_path):
    from bench.plots import _colors, build_curves

    steps = np.array([0, 100, 200])
    for method, variant in [("policy_decorator", "mlp"), ("base", "mlp"), ("fish", "mlp"), ("rlpd", "mlp-modified")]:
        for seed in range(2):
            write_run(tmp_path / "adroit/Pen" / method / variant / f"seed={seed}", "adroit/Pen", method, seed,
                      np.array([0.6, 0.5, 0.7]), steps)
    fig = build_curves(align(load_results(tmp_path), warn=lambda *a, **k: None))
    labels = fig.axes[0].get_legend_handles_labels()[1]
    # the fine-tuning baseline ran on another base: its label says so; the base's own curve is the reference
    assert labels == ["policy_decorator", "base", "fish", "rlpd (mlp-modified)"]
    assert fig.axes[0].get_legend() is not None  # one panel: the legend sits beside it
    long = tmp_path / "long"  # ablation variants have long names: the panel keeps its width
    for variant in ("bet-critic_layer_norm-alpha=0.02", "rnn-critic_layer_norm-alpha=0.01-critic_input=concat"):
        write_run(long / "adroit/Door/policy_decorator" / variant / "seed=0", "adroit/Door", "policy_decorator", 0,
                  np.array([0.6, 0.5, 0.7]), steps)
    fig = build_curves(align(load_results(long), warn=lambda *a, **k: None))
    fig.canvas.draw()
    assert fig.axes[0].get_position().width * fig.get_figwidth() > 3.0  # inches
    assert fig.axes[0].get_legend().get_window_extent().x1 <= fig.bbox.x1  # and the legend fits the figure
    colours = _colors([f"m{i}" for i in range(12)])  # more methods than tab10 has colours
    assert len(set(colours.values())) == 12


def test_the_rliable_figures_use_the_curve_figures_labels_colours_and_a_legend_beside_the_axes(tmp_path):
    from matplotlib.colors import to_rgba

    from bench.plots import build_aggregates, build_curves
    from bench.tables import intervals

    steps = np.array([0, 50_000, 100_000])
    for method, variant, end in [("policy_decorator", "mlp", 0.9), ("base", "mlp", 0.6), ("rlpd", "mlp-modified", 0.88)]:
        for seed in range(8):
            write_run(tmp_path / "adroit/Pen" / method / variant / f"seed={seed}", "adroit/Pen", method, seed,
                      np.array([0.6, 0.5, end - 0.03 * seed]), steps)
    curves = align(load_results(tmp_path), warn=lambda *a, **k: None)
    ax = build_curves(curves).axes[0]
    colour_of = {line.get_label(): to_rgba(line.get_color()) for line in ax.get_lines()}
    figures = dict(build_aggregates(curves, tmp_path / "cache", reps=200))
    for name in ("iqm_curve", "profile"):
        fig = figures[name]
        ax = fig.axes[0]
        legend = ax.get_legend()
        labels = [text.get_text() for text in legend.get_texts()]
        assert labels == ["policy_decorator", "base", "rlpd (mlp-modified)"]  # the curve figure's names
        assert {label: to_rgba(line.get_color()) for label, line in zip(labels, legend.get_lines())} == colour_of
        fig.canvas.draw()  # the legend sits right of the axes, hiding no curve
        assert legend.get_window_extent().x0 >= ax.get_window_extent().x1
    ticks = [t.get_text() for t in figures["iqm_curve"].axes[0].get_xticklabels() if t.get_text()]
    assert "100k" in ticks and "100000" not in ticks  # short numbers: six-digit steps ran into each other
    improvement, names = figures["improvement"].axes
    rows = [t.get_text() for t in names.get_yticklabels()]
    table = intervals(load_results(tmp_path), reps=200, cache_dir=tmp_path / "cache").set_index("algorithm")
    rlpd = table.loc["rlpd"]  # overlaps policy_decorator's seeds: an interval the draws decide
    assert rows == ["base  1.00 [1.00, 1.00]",  # every seed beats the base's
                    f"rlpd (mlp-modified)  {rlpd.p_improvement:.2f} [{rlpd.p_low:.2f}, {rlpd.p_high:.2f}]"]
    assert rlpd.p_low < rlpd.p_improvement < rlpd.p_high  # and the figure shows the table's numbers
    bars = [to_rgba(patch.get_facecolor(), 1.0) for patch in improvement.patches]
    assert bars == [colour_of["base"], colour_of["rlpd (mlp-modified)"]]  # each row in its baseline's colour


def test_the_dashed_base_line_is_drawn_only_where_every_curve_starts_from_one_base(tmp_path):
    from bench.plots import build_curves

    steps = np.array([0, 100, 200])

    def labels(root, runs):
        for method, variant, start in runs:
            write_run(root / "adroit/Pen" / method / variant / "seed=0", "adroit/Pen", method, 0,
                      np.array([start, 0.5, 0.7]), steps)
        return build_curves(align(load_results(root), warn=lambda *a, **k: None)).axes[0].get_legend_handles_labels()[1]

    same = labels(tmp_path / "same", [("policy_decorator", "mlp", 0.6), ("residual_rl", "mlp", 0.6)])
    assert same[-1] == "base policy (step 0)"
    mixed = labels(tmp_path / "mixed", [("policy_decorator", "mlp", 0.6), ("ppo_finetune", "mlp-modified", 0.5)])
    assert "base policy (step 0)" not in mixed  # an average of two bases' step 0 would be nobody's base


def test_a_root_of_sweeps_also_draws_the_folders_of_runs_in_no_sweep_such_as_the_quickstart(tmp_path):
    from bench import rundir

    steps = np.array([0, 100, 200])
    for folder, final in (("study", 0.5), ("quickstart", 0.9)):  # bench quickstart writes no sweep.json
        for seed in range(2):
            write_run(tmp_path / folder / "adroit/Pen/policy_decorator/mlp" / f"seed={seed}", "adroit/Pen",
                      "policy_decorator", seed, np.array([0.4, 0.6, final]), steps)
    rundir.write_sweep(tmp_path / "study", ["run"], [], [])
    write_run(tmp_path / "adroit/Door/sac/nobase/seed=0", "adroit/Door", "sac", 0, np.array([0.1, 0.2, 0.3]), steps)
    plot = subprocess.run([sys.executable, "-m", "bench.cli", "plot", str(tmp_path), "--reps", "50"],
                          capture_output=True, text=True)
    assert plot.returncode == 0, plot.stderr[-1500:]
    for folder in ("study", "quickstart"):
        assert (tmp_path / folder / "figures" / "curves.png").exists(), folder
    assert f"== {tmp_path / 'quickstart'} (runs in no sweep) ==" in plot.stderr
    # a run right under the root cannot be drawn apart from the sweeps: one line says so and how
    notes = [line for line in plot.stderr.splitlines() if line.startswith("note: 1 runs under")]
    assert len(notes) == 1 and "bench plot DIR" in notes[0]
    table = subprocess.run([sys.executable, "-m", "bench.cli", "table", str(tmp_path)], capture_output=True, text=True)
    assert table.returncode == 0, table.stderr
    assert [s.splitlines()[0] for s in table.stdout.split("## ")[1:]] == [str(tmp_path / "quickstart"),
                                                                          str(tmp_path / "study")]
