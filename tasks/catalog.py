"""The paper's eight tasks (and a few fast extra ManiSkill3 tasks), as registry entries.

Numbers are the paper's (Policy Decorator, ICLR 2025, appendix): horizons from ``tab:tasks``,
base-policy success from ``tab:bet_modified`` and
``tab:performance_comparison``. Observation sizes are those of the installed simulators
(ManiSkill3 3.0.1, gymnasium-robotics 1.4.2), which differ from the paper's ManiSkill2 sizes.
"""

from __future__ import annotations

import numpy as np

from tasks.registry import TaskSpec, register_task

MANISKILL_HORIZON = 200
PANDA_PROPRIO = 18  # the state starts with the Panda's 9 joint positions and 9 velocities
WRIST_CAMERA = ("state", "rgb")  # tasks ManiSkill lets the Panda carry its wrist camera in

register_task(TaskSpec(
    id="maniskill/StackCube", suite="maniskill", env_id="StackCube-v1", proprio_dim=PANDA_PROPRIO,
    obs_modes=WRIST_CAMERA,
    control_mode="pd_ee_delta_pos", obs_dim=48, act_dim=4, horizon=MANISKILL_HORIZON,
    paper_obs_dim=55, demo_source="motion_planning", paper_num_demos=1000,
    paper_base_success={"bet": 0.71, "bet_modified": 0.67, "diffusion": 0.99, "mlp": 0.0},
))
register_task(TaskSpec(
    id="maniskill/PegInsertionSide", suite="maniskill", env_id="PegInsertionSide-v1", proprio_dim=PANDA_PROPRIO,
    obs_modes=WRIST_CAMERA,
    control_mode="pd_ee_delta_pose", obs_dim=43, act_dim=7, horizon=MANISKILL_HORIZON,
    paper_obs_dim=50, demo_source="motion_planning", paper_num_demos=1000,
    paper_base_success={"bet": 0.15, "bet_modified": 0.13},
))
register_task(TaskSpec(
    id="maniskill/TurnFaucet", suite="maniskill", env_id="TurnFaucet-v1", proprio_dim=PANDA_PROPRIO,
    obs_modes=WRIST_CAMERA,
    control_mode="pd_ee_delta_pose", obs_dim=33, act_dim=7, horizon=MANISKILL_HORIZON,
    paper_obs_dim=43, demo_source="none", paper_num_demos=1000,
    paper_base_success={"bet": 0.41, "bet_modified": 0.35, "diffusion": 0.55, "mlp": 0.10},
    # CoTPC's split, which the paper follows: demos on 10 faucets, online on 4 novel ones.
    source_model_ids=("5002", "5021", "5023", "5028", "5029", "5045", "5047", "5051", "5056", "5063"),
    target_model_ids=("5014", "5037", "5053", "5062"),
    notes="obs_dim counted from the ManiSkill3 source (assets absent here); the paper's demos came from MPC, "
          "which ManiSkill3 does not ship (no motion-planning solution for this task).",
))
register_task(TaskSpec(
    id="maniskill/PushChair", suite="maniskill", env_id="PushChair-v1",
    control_mode="base_pd_joint_vel_arm_pd_joint_vel", obs_dim=131, act_dim=20,
    horizon=MANISKILL_HORIZON, paper_obs_dim=131, paper_num_demos=1000,
    paper_base_success={"bet": 0.18, "bet_modified": 0.23},
    unavailable_reason="PushChair is a ManiSkill2 (SAPIEN 2) task that ManiSkill3 does not include",
))


# gymnasium-robotics' goal tests (``goal_achieved`` in each env's ``step``), read off the
# observation after the step; Hammer's goal position is not in its observation.
def _door_success(obs: np.ndarray) -> np.ndarray:
    return obs[..., 28] >= 1.35  # the door hinge angle


def _pen_success(obs: np.ndarray) -> np.ndarray:
    distance = np.linalg.norm(obs[..., 39:42], axis=-1)  # pen position - goal position
    similarity = (obs[..., 33:36] * obs[..., 36:39]).sum(-1)  # pen axis . goal axis
    return (distance < 0.075) & (similarity > 0.95)


def _relocate_success(obs: np.ndarray) -> np.ndarray:
    return np.linalg.norm(obs[..., 36:39], axis=-1) < 0.1  # object position - target position


ADROIT = [
    # name, obs, act, horizon, base success (BeT, modified), success from observations, hand
    # joints leading the state (gymnasium-robotics' _get_obs: Door drops its first arm slide)
    ("Door", 39, 28, 300, {"bet": 0.78, "bet_modified": 0.77, "diffusion": 0.99}, _door_success, 27),
    ("Pen", 45, 24, 200, {"bet": 0.65, "bet_modified": 0.63}, _pen_success, 24),
    ("Hammer", 46, 26, 400, {"bet": 0.23, "bet_modified": 0.21}, None, 26),
    ("Relocate", 39, 30, 400, {"bet": 0.20, "bet_modified": 0.13}, _relocate_success, 30),
]
for name, obs_dim, act_dim, horizon, base, success_from_obs, proprio_dim in ADROIT:
    register_task(TaskSpec(
        id=f"adroit/{name}", suite="adroit", env_id=f"AdroitHand{name}-v1", proprio_dim=proprio_dim,
        obs_modes=("state", "rgb"),
        obs_dim=obs_dim, act_dim=act_dim, horizon=horizon, paper_obs_dim=obs_dim,
        demo_source="minari", minari_id=f"D4RL/{name.lower()}/human-v2", paper_num_demos=25,
        paper_base_success=base, success_from_obs=success_from_obs,
    ))

# Not in the paper: fast ManiSkill3 tasks with motion-planning demos and no asset download,
# handy for quick CPU experiments. No paper hyperparameters exist for them.
EXTRA = [
    ("PickCube", "pd_ee_delta_pos", 42, 4, ("state",)),
    ("PushCube", "pd_ee_delta_pos", 35, 4, ("state",)),
    ("PlugCharger", "pd_ee_delta_pose", 46, 7, WRIST_CAMERA),
    ("LiftPegUpright", "pd_ee_delta_pose", 32, 7, ("state",)),
]
for name, control_mode, obs_dim, act_dim, obs_modes in EXTRA:
    register_task(TaskSpec(
        id=f"maniskill/{name}", suite="maniskill", env_id=f"{name}-v1", control_mode=control_mode,
        obs_dim=obs_dim, act_dim=act_dim, horizon=MANISKILL_HORIZON, proprio_dim=PANDA_PROPRIO,
        obs_modes=obs_modes, demo_source="motion_planning", notes="extra task, not in the paper",
    ))
