"""``engine.device``: the learner (networks, replay buffers, updates) on the device, acting on
the CPU with a copy of the networks.

A CPU-only machine has no second device, so the learner here goes to ``meta``, torch's device
that holds shapes but no values: any tensor an update reads from the CPU meets a meta tensor
and raises, as it would against a CUDA one (0-dim CPU scalars mix with both, as on CUDA). Each
method collects real decisions on the real env through its CPU copy, then runs its real updates
(offline phase, SAC round or PPO epoch) on batches from its meta buffers, and every parameter,
buffer row and loss must be on the device. A real GPU run is ``benchmarks/gpu_check.py``'s job;
the CUDA-only tests at the end skip here.
"""

from __future__ import annotations

import pytest
import torch

import methods.engine as engine_module
from methods.engine import EngineConfig, resolve_device
from tests.methods.test_dipo import DP
from tests.methods.test_online import engine_for
from tests.methods.test_rlpd import TANH_BASE, record_door
from tests.methods.test_rot import BET

PPO = ["backbone=ppo", "ppo.rollout=8", "ppo.minibatch=8", "ppo.epochs=1"]
CASES = {  # method: (engine_for arguments, whether it needs the recorded Door demos)
    "sac": ({}, False),
    "policy_decorator": ({}, False),
    "residual_rl": ({}, False),
    "jsrl": ({}, False),
    "sac_finetune": ({**TANH_BASE}, False),
    "rlpd": ({**TANH_BASE}, True),
    "calql": ({"overrides": ["method.pretrain_updates=2", "method.cql_samples=2"], **TANH_BASE}, True),
    "rot": ({"overrides": ["sac.critic_trunk=8"], "arch": "bet", **BET, **TANH_BASE}, True),
    "fish": ({"arch": "bet", **BET}, True),
    "dipo": ({"arch": "diffusion", **DP}, False),
    "ppo_finetune": ({"overrides": PPO, **TANH_BASE}, False),
    "policy_decorator+ppo": ({"overrides": PPO}, False),
}


def _on(device, tensors) -> bool:
    return all(t.device == device for t in tensors)


@pytest.mark.parametrize("name", list(CASES))
def test_the_learner_keeps_every_tensor_on_its_device(name, tmp_path, monkeypatch):
    meta = torch.device("meta")
    monkeypatch.setattr(engine_module, "resolve_device", lambda _: meta)
    # CPU -> CUDA moves keep each Parameter object (optimisers hold them); CPU -> meta would
    # replace them, unless moves swap their contents in place
    monkeypatch.setattr(torch.__future__, "_swap_module_params_on_conversion", True)
    kwargs, needs_demos = CASES[name]
    kwargs = dict(kwargs)
    overrides = [*kwargs.pop("overrides", []), "sac.learning_starts=1", "sac.batch_size=8", "engine.num_envs=2"]
    method = name.split("+")[0]
    engine = engine_for(tmp_path, method, overrides, steps=400,
                        demos=record_door()[0] if needs_demos else None, **kwargs)
    try:
        agent, acting = engine.agent, engine.method.agent
        assert acting is engine.acting_agent and acting is not agent
        assert _on(meta, agent.parameters()) and _on(torch.device("cpu"), acting.parameters())
        assert _on(meta, engine.buffer.data.values())
        if engine.offline is not None:
            assert _on(meta, engine.offline.data.values())
        # torch's multi-tensor helpers refuse meta tensors by name (CUDA has them): their loops here
        real_clip = torch.nn.utils.clip_grad_norm_
        monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_",
                            lambda params, max_norm, foreach=None, **kw: real_clip(params, max_norm, foreach=False, **kw))
        for optimizer in agent.optimizers().values():
            for group in optimizer.param_groups:
                group["foreach"] = False
        losses = []  # each round's summed losses, where the engine would check them on the host
        monkeypatch.setattr(engine, "_account", lambda sums, updates, start: losses.append(sums))
        engine.obs = engine.env.reset()
        if engine.method.pretrain_updates:
            engine._update_round(1, pretraining=True)  # the offline phase's update, on offline batches
        for _ in range(8 if engine.ppo is None else 9):  # PPO: one more than its rollout
            transition, next_keys, done, _ = engine.collect()  # the CPU copy acts
            engine.store_transition(transition, next_keys, done)
        for env in range(len(engine.held)):  # ROT, FISH: the held episodes, relabelled, into the buffer
            engine._store_episode(env)
        assert len(engine.buffer) > 0 or engine.ppo is not None
        assert _on(meta, engine.buffer.data.values())
        if engine.ppo is not None:
            engine._ppo_update()
        else:
            engine._update_round(1)
            engine._update_round(1) if engine.sac.critic_warmup else None
        assert losses and all(_on(meta, sums.values()) for sums in losses), \
            [k for sums in losses for k, v in sums.items() if v.device != meta]
        for optimizer in agent.optimizers().values():  # they step the device's parameters
            params = [p for group in optimizer.param_groups for p in group["params"]]
            assert _on(meta, params) and _on(meta, [t for p in params for t in optimizer.state.get(p, {}).values()
                                                    if torch.is_tensor(t) and t.dim()])
    finally:
        engine.close()


def test_the_device_is_resolved_validated_and_recorded():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="device must be auto, cpu, cuda or cuda:N, got 'tpu'"):
        EngineConfig(device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            EngineConfig(device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_tiny_run_on_cuda_logs_losses_near_the_cpu_runs(tmp_path):
    runs = {}
    for device in ("cpu", "cuda"):
        engine = engine_for(tmp_path / device, "policy_decorator", [f"engine.device={device}"], steps=600)
        engine.run()
        runs[device] = {r["key"]: r["value"] for r in engine.train_rows if r["key"].endswith("_loss")}
        assert engine.summary()["device"].startswith(device)
        engine.close()
    for key, value in runs["cpu"].items():
        assert runs["cuda"][key] == pytest.approx(value, rel=0.2, abs=0.05), key
