"""sac_finetune: the base network as SAC's actor starts as the base, learns only its adapters,
reads the windows the base acted on, and resumes exactly (real Door env, tiny bases)."""

from __future__ import annotations

import pytest
import torch

from methods.method import EVAL, EXPLORE
from tasks.errors import BenchError
from tests.conftest import extended_weights
from tests.methods.test_online import engine_for

OPTS = ["sac.critic_warmup=10", "method.init_log_std=-2"]


@pytest.mark.parametrize("arch, kwargs", [("mlp", {}), ("bet", {"context": 3, "layers": 1, "embed": 16, "heads": 2})])
def test_the_actor_starts_as_the_base_and_learns_only_its_adapters(tmp_path, arch, kwargs):
    engine = engine_for(tmp_path, "sac_finetune", OPTS, arch=arch, **kwargs)
    method, actor = engine.method, engine.agent.actor
    assert actor.adapters > 0
    trainable = {n for n, p in actor.named_parameters() if p.requires_grad}
    assert trainable and all(n == "log_std" or n.endswith((".down", ".up")) for n in trainable)
    obs = engine.eval_env.reset()
    method.reset_eval(torch.ones(len(obs), dtype=torch.bool))
    base = method.eval_act(obs, "eval_base")  # advances the evaluation base's window ...
    mine = method.policy_output(obs, EVAL, actor_in=method.eval_base.window().flatten(1))  # ... read here
    assert torch.allclose(mine, base.clamp(-0.999, 0.999), atol=1e-5)
    frozen = {n: p.clone() for n, p in actor.named_parameters() if not p.requires_grad}
    engine.run()
    after = dict(actor.named_parameters())
    assert all(torch.equal(after[n], p) for n, p in frozen.items()), "the base weights stay frozen"
    assert any(after[n].abs().sum() > 0 for n in trainable if n.endswith(".up")), "adapters moved off B = 0"
    engine.close()


def test_the_stored_windows_are_the_ones_the_base_acted_on(tmp_path):
    engine = engine_for(tmp_path, "sac_finetune", OPTS, arch="rnn", hidden=16, layers=1, history=4)
    method = engine.method
    method.agent = engine.agent
    obs = engine.env.reset()
    out = method.act(obs, EXPLORE, 0)
    assert torch.equal(out.extras["window"], method.base.window().flatten(1))
    step = engine.env.step(out.action[:, 0])
    done = step.done
    nxt = method.after_decision(step.obs, step.final_obs, done)["window_next"]
    method.act(step.obs, EXPLORE, 2)
    assert torch.equal(nxt[~done], method.base.window().flatten(1)[~done])
    engine.close()


def test_full_fine_tuning_with_rank_0_and_chunked_bases_refused(tmp_path):
    engine = engine_for(tmp_path / "full", "sac_finetune", [*OPTS, "method.lora_rank=0"])
    assert engine.agent.actor.adapters == 0 and all(p.requires_grad for p in engine.agent.actor.parameters())
    engine.close()
    with pytest.raises(BenchError, match="chunks of"):
        engine_for(tmp_path / "dp", "sac_finetune", OPTS, arch="diffusion")


def test_a_resumed_fine_tuning_run_ends_where_an_uninterrupted_one_does(tmp_path):
    def make(name):
        return lambda steps: engine_for(tmp_path / name, "sac_finetune", OPTS, steps=steps, arch="rnn",
                                        hidden=16, layers=1, history=4)  # the same seeded tiny base each time
    whole = extended_weights(make("whole"), 1200, 1200)
    assert torch.equal(extended_weights(make("part"), 800, 1200), whole)
