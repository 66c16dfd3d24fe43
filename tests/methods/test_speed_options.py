"""The update's speed levers: the default multi-tensor Adam is the plain loop's Adam bit for bit
(so the committed runs keep their numbers), and the options that change numbers (fused Adam,
bf16 autocast) stay within a stated distance of fp32 over a few updates; bad values are refused."""

import copy
import subprocess
import sys

import pytest
import torch

from methods.engine import EngineConfig
from methods.method import MethodContext, get_method
from methods.sac import SACAgent, SACConfig
from tasks.registry import get_task


def _agent_and_batches(cfg: SACConfig, updates: int = 8):
    spec = get_task("adroit/Door")
    cls = get_method("sac")
    method = cls(cls.Config(), MethodContext(spec, 1, 1, None, None, 1, 0, torch.Generator()))
    torch.manual_seed(0)
    agent = SACAgent(cfg, method.actor_in_dim, method.actor_out_dim, spec.obs_dim, method.critic_action_dim)
    method.agent = agent
    g = torch.Generator().manual_seed(3)
    batches = [{"obs": torch.randn(64, spec.obs_dim, generator=g), "next_obs": torch.randn(64, spec.obs_dim, generator=g),
                "actor_out": torch.rand(64, spec.act_dim, generator=g) * 2 - 1,
                "reward": -torch.randint(0, 2, (64,), generator=g).float(), "terminated": torch.zeros(64)}
               for _ in range(updates)]
    return agent, method, batches


def _train(agent, method, batches, context=None):
    g = torch.Generator().manual_seed(5)
    losses = []
    for batch in batches:
        with context or torch.autocast("cpu", enabled=False):
            losses.append(float(agent.update(batch, method, g)["critic_loss"]))
    return losses, torch.cat([p.detach().flatten() for p in agent.parameters()])


def test_default_adam_is_multi_tensor_and_gives_the_loop_adams_numbers():
    cfg = SACConfig(batch_size=64, hidden=(32, 32))
    agent, method, batches = _agent_and_batches(cfg)
    for name in ("actor_optim", "critic_optim", "entropy_optim"):
        assert getattr(agent, name).defaults["foreach"] is True
    loop = copy.deepcopy(agent)  # the same agent with per-tensor-loop Adams
    loop.actor_optim = torch.optim.Adam([p for p in loop.actor.parameters() if p.requires_grad], lr=cfg.actor_lr,
                                        foreach=False)
    loop.critic_optim = torch.optim.Adam(loop.critic.parameters(), lr=cfg.critic_lr, foreach=False)
    loop.entropy_optim = torch.optim.Adam([loop.log_entropy_coef], lr=cfg.critic_lr, foreach=False)
    ours, ours_params = _train(agent, method, batches)
    theirs, their_params = _train(loop, method, batches)
    assert ours == theirs
    assert torch.equal(ours_params, their_params)


@pytest.mark.parametrize("lever", ["fused_adam", "bf16"])
def test_number_changing_levers_stay_near_fp32(lever):
    cfg = SACConfig(batch_size=64, hidden=(32, 32), critic_lr=1e-3, actor_lr=1e-3)
    agent, method, batches = _agent_and_batches(cfg)
    reference, reference_params = _train(agent, method, batches)
    if lever == "fused_adam":
        agent, method, batches = _agent_and_batches(SACConfig(**{**cfg.__dict__, "fused_adam": True}))
        losses, params = _train(agent, method, batches)
        tolerance = 1e-5
    else:
        agent, method, batches = _agent_and_batches(cfg)
        losses, params = _train(agent, method, batches, torch.autocast("cpu", dtype=torch.bfloat16))
        tolerance = 0.05  # bfloat16 keeps 8 bits of mantissa
    assert not torch.equal(params, reference_params), "the lever changed nothing: is it applied?"
    assert torch.allclose(torch.tensor(losses), torch.tensor(reference), rtol=tolerance, atol=tolerance)
    assert (params - reference_params).abs().max() < 10 * tolerance


def test_engine_precision_is_validated():
    with pytest.raises(ValueError, match="precision must be one of fp32, bf16"):
        EngineConfig(precision="fp16")
    done = subprocess.run([sys.executable, "-m", "bench.cli", "train", "adroit/Pen", "--method", "sac",
                           "--set", "engine.precision=half"], capture_output=True, text=True)
    assert done.returncode != 0
    assert done.stderr.strip().splitlines() == [
        "bench: error: --set engine.precision=half: precision must be one of fp32, bf16, got 'half'"]
