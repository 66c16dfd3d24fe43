"""Cal-QL: Monte-Carlo returns of the demos, its scaled reward (x10 + 5) online and offline and
the returns of it, the calibrated conservative term by hand, the max backup, the entropy
coefficient's handoff, and the offline phase on the real Door env (resumed exactly)."""

from __future__ import annotations

import math
import time

import pytest
import torch

from bench.training import resolve
from methods.offline import mc_returns
from methods.sac import SACAgent, SACConfig
from tests.conftest import extended_weights
from tests.methods.test_online import TINY, engine_for
from tests.methods.test_rlpd import DOOR, TANH_BASE, record_door


def test_mc_returns_sum_to_the_success_and_value_a_failure_as_its_reward_forever():
    gamma = 0.9
    success = mc_returns(torch.tensor([-1.0, -1.0, 0.0]), torch.tensor([0.0, 0.0, 1.0]), gamma)
    assert success.tolist() == pytest.approx([-1 - 0.9, -1.0, 0.0])
    failure = mc_returns(torch.full((4,), -1.0), torch.zeros(4), gamma)
    assert failure.tolist() == pytest.approx([-10.0] * 4)


def calql_engine(path, dataset, overrides=(), steps=800):
    # the tiny base's identity normalisation and one-frame window: the actor reads the observation
    return engine_for(path, "calql", ["method.pretrain_updates=24", "method.cql_samples=3", *overrides],
                      steps=steps, demos=dataset, **TANH_BASE)


def test_the_conservative_term_by_hand_and_only_on_offline_batches(tmp_path):
    dataset, _ = record_door()
    engine = calql_engine(tmp_path, dataset)
    method, agent = engine.method, engine.agent
    torch.manual_seed(4)
    with torch.no_grad():
        for p in agent.critic.parameters():
            p.add_(torch.randn_like(p) * 0.3)
        agent.actor.log_std.fill_(-1.0)
    batch = engine.offline.sample(5, torch.Generator().manual_seed(0))
    batch["mc_return"] = torch.tensor([-30.0, 40.0, -2.0, 50.0, -1.0])  # two above the actor's -log pi ~ 20
    gen = torch.Generator().manual_seed(7)
    got = method.critic_loss_extra(agent, batch, gen)

    ref, n, width = torch.Generator().manual_seed(7), 3, 28
    with torch.no_grad():
        expected = 0.0
        here = batch["obs"].repeat_interleave(n, 0)
        a_here, logp_here = agent.actor(here, ref)
        a_there, logp_there = agent.actor(batch["next_obs"].repeat_interleave(n, 0), ref)
        a_rand = torch.rand(5 * n, width, generator=ref) * 2 - 1
        for member in agent.critic.members:
            def q(obs, action, member=member):
                return member(torch.cat([obs, action], -1)).squeeze(-1)
            for b in range(5):
                s = batch["obs"][b:b + 1].expand(n, -1)
                g = batch["mc_return"][b]
                sl = slice(b * n, (b + 1) * n)
                values = torch.cat([q(s, a_rand[sl]) + width * math.log(2),
                                    torch.maximum(q(s, a_there[sl]), g) - logp_there[sl],
                                    torch.maximum(q(s, a_here[sl]), g) - logp_here[sl]])
                data = q(batch["obs"][b:b + 1], batch["actor_out"][b:b + 1])[0]
                expected += (torch.logsumexp(values, 0) - data) / 5
    assert got.item() == pytest.approx(expected.item(), rel=1e-5)
    method.cfg.calibrated = False  # plain CQL: the clamp was active on this batch
    assert method.critic_loss_extra(agent, batch, torch.Generator().manual_seed(7)).item() < got.item() - 1e-3
    online = {k: v for k, v in batch.items() if k != "mc_return"}
    assert method.critic_loss_extra(agent, online, gen) == 0.0
    engine.close()


def test_the_critic_learns_the_scaled_reward_online_and_offline_and_g_is_its_return(tmp_path):
    """r' = 10 r + 5 on the shifted {-1, 0} reward (the official Adroit script's scale and bias, in
    its order): {-5, 5} in the demo rows and in the online transitions; G sums r' with gamma, a
    failed demo's G is r' / (1 - gamma); the env's success and returns are untouched."""
    dataset, _ = record_door()
    engine = calql_engine(tmp_path, dataset)
    gamma, method = engine.sac.gamma, engine.method
    data = engine.offline.data
    row = 0
    for episode in method.offline_transitions():  # the rows in the offline buffer's order
        success, length = bool(episode["terminated"][-1]), len(episode["reward"])
        scaled = [10 * (float(r) - 1) + 5 for r in episode["reward"]]  # shift, then scale and bias
        assert data["reward"][row:row + length].tolist() == scaled
        if success:
            want = [sum(gamma ** (k - t) * scaled[k] for k in range(t, length)) for t in range(length)]
        else:
            want = [-5 / (1 - gamma)] * length  # -166.7, not the {-1, 0} reward's -33.3
        assert data["mc_return"][row:row + length].tolist() == pytest.approx(want, rel=1e-5)
        row += length
    assert row == len(engine.offline) and sorted(data["reward"].unique().tolist()) == [-5.0, 5.0]
    engine.obs = engine.env.reset()
    transition, _, _, episodes = engine.collect()  # the first online decision: no success yet
    assert transition["reward"].tolist() == [-5.0, -5.0] and not episodes
    method.cfg.reward_scale, method.cfg.reward_bias = 1.0, 0.0  # the shared reward
    assert method.reward_transform(torch.tensor([-1.0, 0.0])).tolist() == [-1.0, 0.0]
    engine.close()


def test_the_calibrated_values_are_max_of_q_and_the_return_of_the_scaled_reward(tmp_path):
    """On the successful demo's last three rows (r' = -5, -5, 5): Q_cal = max(Q, G) for pi(s)'s
    and pi(s')'s actions, G = [-5 - 5 g + 5 g^2, -5 + 5 g, 5] (with the {-1, 0} reward it would
    be [-1 - g, -1, 0], and the bound of the last row 0 instead of 5)."""
    dataset, _ = record_door()
    engine = calql_engine(tmp_path, dataset)
    method, agent, g, n = engine.method, engine.agent, engine.sac.gamma, 3
    episodes = method.offline_transitions()
    k = next(i for i, e in enumerate(episodes) if e["terminated"][-1] > 0)
    end = sum(len(e["reward"]) for e in episodes[:k + 1])
    batch = {key: value[end - 3:end] for key, value in engine.offline.data.items()}
    bound = torch.tensor([-5 - 5 * g + 5 * g ** 2, -5 + 5 * g, 5.0]).repeat_interleave(n)
    _, q_there, _, q_here, _ = method.conservative_values(agent, batch, torch.Generator().manual_seed(7))
    ref = torch.Generator().manual_seed(7)  # the same draws: pi(s) first, then pi(s')
    rep = {key: value.repeat_interleave(n, 0) for key, value in batch.items()}
    with torch.no_grad():
        raw_here = agent.q(rep["obs"], agent.actor(rep["window"], ref)[0])
        raw_there = agent.q(rep["obs"], agent.actor(rep["window_next"], ref)[0])
    assert torch.allclose(q_here, torch.maximum(raw_here, bound), atol=1e-6)
    assert torch.allclose(q_there, torch.maximum(raw_there, bound), atol=1e-6)
    assert (raw_here < bound).any() and (raw_here > bound).any()  # the bound binds on some values only
    engine.close()


def test_the_entropy_coefficient_is_tuned_offline_and_handed_on_with_its_optimiser(tmp_path):
    """As the official code: one coefficient, auto-tuned toward -|A| in the offline phase, carried
    with its Adam state into the online phase, and backed up into no TD target."""
    config = resolve(DOOR, "calql", "mlp", overrides=TINY)
    assert config.sac.autotune and not config.sac.entropy_backup
    dataset, _ = record_door()
    engine = calql_engine(tmp_path, dataset, steps=400)
    agent, method = engine.agent, engine.method
    assert agent.target_entropy == -28.0  # -|A| on Door
    start = float(agent.log_entropy_coef.detach())
    engine.obs, engine._wall_start = engine.env.reset(), time.perf_counter()  # as run() sets them
    engine.pretrain()
    handed = float(agent.log_entropy_coef.detach())
    state = agent.entropy_optim.state[agent.log_entropy_coef]
    assert handed != start and int(state["step"]) == 24
    batch = engine.offline.sample(8, torch.Generator().manual_seed(0))
    agent.update({k: v for k, v in batch.items() if k != "mc_return"}, method, torch.Generator().manual_seed(1))
    assert int(agent.entropy_optim.state[agent.log_entropy_coef]["step"]) == 25  # the same optimiser goes on
    assert abs(float(agent.log_entropy_coef.detach()) - handed) < 10 * config.sac.critic_lr
    engine.close()


def test_the_max_backup_takes_the_best_of_k_sampled_next_actions():
    torch.manual_seed(0)
    agent = SACAgent(SACConfig(hidden=(8,), gamma=0.9, entropy_backup=False, target_samples=4, log_std_min=-1.0),
                     actor_in=2, actor_out=1, critic_obs=2, critic_act=1)

    class Plain:
        def actor_input(self, obs, batch, next_state):
            return obs

        def critic_action(self, out, batch, next_state):
            return out

    batch = {"next_obs": torch.randn(3, 2), "reward": torch.tensor([0.0, -1.0, 0.5]),
             "terminated": torch.tensor([0.0, 0.0, 1.0]), "obs": torch.randn(3, 2)}
    y = agent.sac_target(batch, Plain(), torch.tensor(0.0), torch.Generator().manual_seed(2))
    with torch.no_grad():
        nxt = batch["next_obs"].repeat_interleave(4, 0)
        action, _ = agent.actor(nxt, torch.Generator().manual_seed(2))
        q = agent.q(nxt, action, target=True).min(0).values.view(3, 4)
    expected = batch["reward"] + 0.9 * (1 - batch["terminated"]) * q.max(1).values
    assert torch.allclose(y, expected, atol=1e-6)
    assert not torch.allclose(y, batch["reward"] + 0.9 * (1 - batch["terminated"]) * q[:, 0], atol=1e-4)


def test_the_offline_phase_runs_first_is_evaluated_at_step_0_and_is_not_repeated_on_resume(tmp_path):
    dataset, _ = record_door()
    whole = calql_engine(tmp_path / "whole", dataset)
    whole.run()
    first = whole.eval_rows[0]
    assert first["env_step"] == 0 and first["updates"] == 24 and first["policy"] == "learned"
    assert whole.count.updates > 24 and whole.count.pretrained
    weights = torch.cat([p.flatten() for p in whole.agent.parameters()])
    whole.close()
    assert torch.equal(extended_weights(lambda steps: calql_engine(tmp_path / "part", dataset, steps=steps), 400, 800),
                       weights)  # the offline phase is not repeated


def test_the_offline_target_is_cqls_max_backup_and_the_online_one_sacs(tmp_path):
    dataset, _ = record_door()
    config = resolve(DOOR, "calql", "mlp", overrides=TINY)
    assert config.sac.target_samples == 1 and not config.sac.entropy_backup  # online: SAC's, no entropy backup
    engine = calql_engine(tmp_path, dataset)
    agent, method, seen = engine.agent, engine.method, []
    plain_target = agent.sac_target

    def spy(batch, method, beta, generator, target_samples=None, entropy_backup=None):
        seen.append((target_samples, entropy_backup))
        return plain_target(batch, method, beta, generator, target_samples, entropy_backup)

    agent.sac_target = spy
    batch = engine.offline.sample(8, torch.Generator().manual_seed(0))
    method.pretrain_update(agent, batch, torch.Generator().manual_seed(1))
    online = {k: v for k, v in batch.items() if k != "mc_return"}
    agent.update(online, method, torch.Generator().manual_seed(1))  # as the engine's online rounds call it
    assert seen == [(10, False), (None, None)]  # None: the config's, 1 sample without the entropy backup
    engine.close()


def test_a_long_offline_phase_logs_its_progress_and_the_sweep_line_shows_it(tmp_path):
    import json
    import types

    from bench import rundir
    from bench.executors import run_progress

    dataset, _ = record_door()
    engine = calql_engine(tmp_path, dataset, steps=400)
    engine.run()
    offline = [(r["env_step"], r["value"]) for r in engine.train_rows if r["key"] == "offline_updates"]
    assert [u for _, u in offline] == [4, 8, 12, 16, 20, 24] and {s for s, _ in offline} == {0}  # every round here
    engine.close()
    # the run's own records half-way through its offline phase: the sweep line reads them
    run_dir = tmp_path / "run"
    (run_dir / rundir.CONFIG).write_text(json.dumps({"config": {"engine": {"total_steps": 400}}}))
    # each log row's keys are contiguous, offline_updates first: cut where the row at 16 updates starts
    half = engine.train_rows[:next(i for i, r in enumerate(engine.train_rows)
                                   if r["key"] == "offline_updates" and r["value"] == 16)]
    rundir.atomic_write(run_dir / rundir.TRAIN, "env_step,wall_time,key,value\n" + "".join(
        f"{r['env_step']},{r['wall_time']},{r['key']},{r['value']}\n" for r in half))
    (run_dir / rundir.EVALS).unlink(missing_ok=True)
    spec = types.SimpleNamespace(method="calql", seed=0, run_dir=lambda out: run_dir)
    line = run_progress(spec, tmp_path)
    assert line.startswith("calql seed=0: 0/400, offline phase 12/24 updates, ETA ")


def test_a_run_killed_in_its_offline_phase_resumes_there_exactly(tmp_path):
    """The offline phase checkpoints every 5% of its updates (here every round of 4): a run killed
    after the checkpoint at 12 of 24 updates resumes from it, not from scratch, and ends with
    the uninterrupted run's weights and logs."""
    dataset, _ = record_door()
    whole = calql_engine(tmp_path / "whole", dataset, steps=400)
    whole.run()
    weights = torch.cat([p.flatten() for p in whole.agent.parameters()])
    whole.close()

    class Killed(Exception):
        pass

    part = calql_engine(tmp_path / "part", dataset, steps=400)
    save = part.store.save_checkpoint

    def save_then_die(state):
        save(state)
        if state["counters"]["updates"] == 12:
            raise Killed
    part.store.save_checkpoint = save_then_die
    with pytest.raises(Killed):
        part.run()
    part.close()
    resumed = calql_engine(tmp_path / "part", dataset, steps=400)
    done_before = []
    resumed.method.pretrain_update = (lambda update: lambda *a: done_before.append(1) or update(*a))(
        resumed.method.pretrain_update)
    resumed.run()
    assert len(done_before) == 12  # the 12 remaining offline updates, not all 24
    assert torch.equal(torch.cat([p.flatten() for p in resumed.agent.parameters()]), weights)
    drop_timing = lambda rows: [(r["env_step"], r["key"], r["value"]) for r in rows  # noqa: E731
                                if r["key"] != "sps" and not r["key"].endswith("_seconds")]
    assert drop_timing(resumed.train_rows) == drop_timing(whole.train_rows)
    resumed.close()
