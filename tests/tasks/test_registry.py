import pytest

from tasks.errors import BenchError
from tasks.registry import TaskSpec, get_task, list_tasks, register_task, resolve_tasks

PAPER_TASKS = ["maniskill/StackCube", "maniskill/PegInsertionSide", "maniskill/TurnFaucet",
               "maniskill/PushChair", "adroit/Door", "adroit/Pen", "adroit/Hammer", "adroit/Relocate"]
AVAILABLE_HERE = ["maniskill/StackCube", "maniskill/PegInsertionSide", "adroit/Door",
                  "adroit/Pen", "adroit/Hammer", "adroit/Relocate"]


def test_paper_tasks_registered_with_paper_numbers():
    ids = [t.id for t in list_tasks()]
    assert all(t in ids for t in PAPER_TASKS)
    stack = get_task("maniskill/StackCube")
    assert (stack.env_id, stack.control_mode, stack.act_dim, stack.horizon) == (
        "StackCube-v1", "pd_ee_delta_pos", 4, 200)
    from methods.plugins.policy_decorator import paper_hparams

    assert paper_hparams(stack.id, "bet", chunked=False) == (1_000_000, 0.03)
    assert paper_hparams("adroit/Pen", "cnn", chunked=True) == (100_000, 0.2)  # Diffusion Policy's entry
    assert stack.paper_base_success["bet"] == 0.71
    assert [get_task(f"adroit/{n}").horizon for n in ("Door", "Pen", "Hammer", "Relocate")] == [
        300, 200, 400, 400]
    assert get_task("maniskill/PegInsertionSide").control_mode == "pd_ee_delta_pose"


@pytest.mark.parametrize("task_id", AVAILABLE_HERE)
def test_paper_tasks_available(task_id):
    ok, reason = get_task(task_id).availability()
    assert ok, reason


def test_pushchair_unavailable_with_reason():
    ok, reason = get_task("maniskill/PushChair").availability()
    assert not ok and "ManiSkill3" in reason


def test_turnfaucet_needs_assets_and_has_split():
    from tasks.maniskill import import_maniskill, missing_assets

    import_maniskill()
    spec = get_task("maniskill/TurnFaucet")
    assert len(spec.model_ids("source")) == 10 and len(spec.model_ids("target")) == 4
    assert not set(spec.model_ids("source")) & set(spec.model_ids("target"))
    if not missing_assets("TurnFaucet-v1"):
        pytest.skip("faucet assets are installed here")
    ok, reason = spec.availability()
    assert not ok and "python -m mani_skill.utils.download_asset partnet_mobility_faucet" in reason
    with pytest.raises(BenchError, match="download_asset"):
        spec.require_available()


def test_unknown_task_names_valid_ones():
    with pytest.raises(BenchError) as info:
        get_task("maniskill/Stackcube")
    message = str(info.value)
    assert "did you mean 'maniskill/StackCube'" in message and "adroit/Door" in message
    assert "\n" not in message


def test_resolve_selectors():
    assert [t.id for t in resolve_tasks("adroit")] == [f"adroit/{n}" for n in ("Door", "Pen", "Hammer", "Relocate")]
    assert len(resolve_tasks("all")) == len(list_tasks())
    assert [t.id for t in resolve_tasks("adroit/Door,adroit/Door,maniskill/StackCube")] == [
        "adroit/Door", "maniskill/StackCube"]
    with pytest.raises(BenchError):
        resolve_tasks("adroit/Nope")


def test_register_rejects_duplicates_and_bad_suites():
    spec = get_task("adroit/Door")
    with pytest.raises(ValueError, match="already registered"):
        register_task(spec)
    with pytest.raises(ValueError, match="unknown suite"):
        register_task(TaskSpec(id="nosuch/X", suite="nosuch", env_id="X", obs_dim=1, act_dim=1, horizon=1))
    with pytest.raises(ValueError, match="taken by 'adroit/Door'"):  # gymnasium ids carry the name only
        register_task(TaskSpec(id="maniskill/Door", suite="maniskill", env_id="X", obs_dim=1, act_dim=1, horizon=1))
    assert [t.id for t in list_tasks() if t.name == "Door"] == ["adroit/Door"]
