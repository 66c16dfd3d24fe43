"""The README's first job: a base policy trained from demonstrations, then improved online.

``bench quickstart`` trains an MLP base on 25 expert Pen demonstrations, keeps a deliberately
imperfect checkpoint (~65% success, the paper's Pen BeT), and refines it with Policy Decorator
beside the base alone, 2 seeds in parallel; it ends with the sweep's table and figures and one
line with the improvement. Everything it reports comes from what it trains or finds stored from
its own earlier runs (``bench run`` resumes, so a second call only prints).

``bench quickstart --pipeline`` is the ManiSkill check instead: motion-planning demos for
StackCube, an open-loop replay, a tiny BeT and a tiny sweep (a pipeline check, not a result).
"""

from __future__ import annotations

import os
from pathlib import Path

TASK = "adroit/Pen"
MINARI_ID = "D4RL/pen/expert-v2"  # the DAPG expert's rollouts; 25 of them stand in for the paper's 25 human demos
NUM_DEMOS = 25
BASE_ARCH = "mlp"
BASE_OVERRIDES = ["eval.every=250", "eval.episodes=40"]
BASE_TARGET = 0.65  # the paper's Pen BeT success (tab:bet_modified): a base with room to improve
METHODS = "policy_decorator,base"
STEPS = 80_000
# Policy Decorator as in the Pen study's best variant (results/pen_study, mlp-critic_layer_norm): alpha 0.3
# (the paper's Pen value), H 20k (its 100k scaled to a CPU budget), a LayerNorm critic (not the
# paper's: it halves the early dip, results/collapse_study), and learning rates 3e-4 (RLPD's; the
# paper's 1e-4 ends at its base at 80k on these seeds, docs/quickstart.md). 80k env steps is what two seeds
# do in about 9 minutes on 2 cores. One torch thread per run: the thread count changes the
# initial weights (QR) and so the numbers.
ONLINE_OVERRIDES = ["sac.learning_starts=2000", "sac.critic_layer_norm=True", "sac.actor_lr=3e-4",
                    "sac.critic_lr=3e-4", "engine.threads=1",
                    "policy_decorator:method.alpha=0.3", "policy_decorator:method.H=20000"]

PIPELINE_ONLINE = ["sac.learning_starts=500", "sac.batch_size=128", "engine.eval_every=750",
                   "engine.eval_episodes=4", "engine.checkpoint_every=750", "engine.log_every=250"]
PIPELINE_BASE = ["optim.steps=300", "optim.batch_size=64", "eval.every=300", "eval.episodes=10",
                 "eval.final_episodes=10"]


def run_quickstart(demos: str | None, seeds: int, steps: int, out: Path, list_tasks) -> int:
    """Base, then Policy Decorator on it; returns the exit status."""
    from bench.bases import checkpoint_near, obtain_base

    print("== tasks ==")
    list_tasks()
    source = demos or f"Minari {MINARI_ID}"
    print(f"\n== an {BASE_ARCH.upper()} base on {NUM_DEMOS} expert demos for {TASK} ({source}), "
          f"keeping a checkpoint near {BASE_TARGET:.0%} success ==")
    trained, data = obtain_base(TASK, BASE_ARCH, "quick", BASE_OVERRIDES, demos_path=demos,
                                minari_id=None if demos else MINARI_ID, num_demos=NUM_DEMOS,
                                file_hint="--demos PATH")
    checkpoint, chosen = checkpoint_near(trained.run_dir, BASE_TARGET)
    print(f"demos: {data.path}; base trained for {trained.steps} steps ({trained.wall_time:.0f} s"
          f"{', stored' if trained.cached else ''}); checkpoint at step {chosen['step']}: "
          f"{chosen['success_once']:.0%} selection success")
    print(f"\n== Policy Decorator refining it online beside the base alone: {seeds} seed(s) x {steps:,} env "
          f"steps, one process per core (`bench run` runs real sweeps) ==")
    frame = _sweep(METHODS, TASK, BASE_ARCH, seeds, steps, ONLINE_OVERRIDES, out, str(checkpoint))
    if frame is None:
        return 1
    row = frame[frame.method == "policy_decorator"].iloc[0]
    print(f"Policy Decorator: base {row.base:.2f} -> {row.final_mean:.2f} after {steps:,} env steps "
          f"({100 * (row.final_mean - row.base):+.0f} points, mean of {row.seeds} seed(s))")
    return 0


def run_pipeline_check(num: int, workers: int | None, out: Path, list_tasks) -> int:
    """ManiSkill end to end at toy sizes: demos, replay, BeT, a sweep."""
    from bench.bases import obtain_base
    from tasks.demos import obtain
    from tasks.envs import make_vec_env

    print("== tasks ==")
    list_tasks()
    print(f"\n== {num} motion-planning demos for maniskill/StackCube ==")
    result = obtain("maniskill/StackCube", num=num, workers=workers)
    print(f"{result.dataset.num_episodes} demos, success {result.dataset.success_rate:.0%}: {result.path}")
    print("\n== replaying the first demo open-loop in a fresh env ==")
    episode = result.dataset.episodes[0]
    with make_vec_env("maniskill/StackCube", num_envs=1, seed=0) as env:
        env.reset_envs([0], [episode.seed])
        success = False
        for action in episode.actions:
            step = env.step(action[None])
            success |= bool(step.success[0])
            if step.done[0]:
                break
    print(f"replay of seed {episode.seed}: {'success' if success else 'FAILED'}")
    if not success:
        return 1
    print("\n== a tiny Behavior Transformer on those demos (a pipeline check, not a good policy: "
          "`bench train-base` trains real ones) ==")
    trained, _ = obtain_base("maniskill/StackCube", "bet", "quick", PIPELINE_BASE, num_demos=num)
    print(f"BeT: success {trained.final_success:.0%} over {trained.final_episodes} episodes after "
          f"{trained.steps} steps ({trained.wall_time:.0f} s); checkpoint {trained.checkpoint}")
    print("\n== a tiny sweep: Policy Decorator, Residual RL and the base alone, 2 seeds x 1500 env steps ==")
    frame = _sweep("policy_decorator,residual_rl,base", "maniskill/StackCube", "bet", 2, 1500,
                   PIPELINE_ONLINE, out, str(trained.checkpoint))
    return 1 if frame is None else 0


def _sweep(methods: str, task: str, base: str, seeds: int, steps: int, overrides: list[str], out: Path,
           checkpoint: str):
    """Run the sweep on this machine, print its table and figures; its summary, or None if a run failed."""
    from bench.executors import LocalPool
    from bench.plots import make_figures
    from bench.results import load_results
    from bench.sweep import expand
    from bench.tables import render, summary

    specs, _ = expand(methods, task, seeds, base=base, steps=steps, overrides=overrides)
    outcomes = LocalPool(max(1, min(4, os.cpu_count() or 1))).run(specs, out, {(task, base): checkpoint})
    if any(o.status != "done" for o in outcomes):
        return None
    table = load_results(out)
    frame = summary(table)
    print(render(frame, "markdown"), end="")
    figures = make_figures(table, out / "figures", cache_dir=out / ".cache", reps=500)
    print("figures: " + ", ".join(str(p) for p in figures if p.suffix == ".png"))
    return frame
