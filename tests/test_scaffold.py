"""The task scaffold: one rule for the hold, the goal carry and the privileged labels, given to every learned
method alike, and a BVCF that knows no task."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from bvcf.policy_interface import Policy
from bvcf.registry import METHODS, build_policy, method_config
from bvcf.scaffold import LATCH_KEYS, ScaffoldedPolicy, scaffold_batch, task_scaffold
from bvcf.tasks import TASK_IDS
from bvcf.tasks.scaffold import HOLD_WAIT_STEPS, PLACE_RADIUS, hold_latch, step_latch
from bvcf.train import TrainConfig, build_actor, check_config, policy_fields, run_scaffold

ROOT = Path(__file__).resolve().parents[1]
OFFLINE = [name for name, (_, cls) in METHODS.items() if cls.learns == "offline"]


def test_the_hold_latch_follows_the_executed_gripper_commands():
    gripper = torch.tensor([1.0, 1.0, -1.0, -1.0, -1.0, 1.0, -1.0])
    tcp = torch.arange(21, dtype=torch.float32).reshape(7, 3)
    latched, points, counts = hold_latch(gripper, tcp)
    assert latched.tolist() == [False, False, False, True, True, True, False]
    assert counts.tolist() == [0, 0, 0, 1, 2, 3, 0]
    torch.testing.assert_close(points[3], tcp[3])
    torch.testing.assert_close(points[5], tcp[3])  # held from the first latched step
    assert float(points[0].abs().sum()) == 0.0 and float(points[6].abs().sum()) == 0.0
    # the step-by-step rule of act gives the same
    state, point, count = torch.zeros(1, dtype=torch.bool), torch.zeros(1, 3), torch.zeros(1, dtype=torch.long)
    previous = torch.ones(1)
    for t in range(7):
        state, point, count = step_latch(state, point, count, previous, tcp[t: t + 1])
        assert bool(state[0]) == bool(latched[t]) and int(count[0]) == int(counts[t])
        torch.testing.assert_close(point[0], points[t])
        previous = gripper[t: t + 1]


class Closing(Policy):
    """A policy that always asks to move +x, turn, and close the gripper; it sees what the scaffold hands it."""

    def __init__(self):
        super().__init__()
        self.seen, self.received = [], []

    def reset(self, env_ids=None):
        pass

    def executed(self, action):
        self.received.append(action.clone())

    def act(self, obs):
        self.seen.append(obs.clone())
        action = torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, 0.5, -1.0]]).expand(obs.batch_size[0], 7).clone()
        return TensorDict(action=action, batch_size=obs.batch_size)


def _obs(tcp, goal=None):
    obs = TensorDict(tcp_pose=torch.cat([torch.tensor(tcp).float(), torch.tensor([0.0, 1, 0, 0])])[None],
                     batch_size=[1])
    if goal is not None:
        obs["goal_position"] = torch.tensor([goal]).float()
    return obs


def test_a_latched_policy_waits_while_the_jaws_close_then_rises_to_the_hold_point_and_holds_still():
    scaffold = task_scaffold("UR5eGrasp-v1")
    inner = Closing()
    policy = ScaffoldedPolicy(inner, scaffold)
    policy.reset()
    first = policy.act(_obs([0.1, 0.0, 0.05]))
    torch.testing.assert_close(first["action"][0, :3], torch.tensor([1.0, 0.0, 0.0]))  # free: the policy's
    actions = [policy.act(_obs([0.1, 0.0, 0.05]))["action"][0] for _ in range(HOLD_WAIT_STEPS)]
    for action in actions[:-1]:  # latched, the jaws closing: stand still at the latch point
        torch.testing.assert_close(action[:6], torch.zeros(6))
        assert float(action[6]) == -1.0  # the gripper stays the policy's
    assert float(actions[-1][2]) > 0 and float(actions[-1][:2].abs().max()) == 0  # then up, hold_lift above
    assert bool(inner.seen[-1]["hold_latched"][0]) and int(inner.seen[-1]["hold_steps"][0]) == HOLD_WAIT_STEPS
    torch.testing.assert_close(inner.seen[-1]["hold_position"][0], torch.tensor([0.1, 0.0, 0.05]))
    at_hold = policy.act(_obs([0.1, 0.0, 0.05 + scaffold.hold_lift]))["action"][0]
    torch.testing.assert_close(at_hold[:6], torch.zeros(6), atol=1e-6, rtol=0)  # there, it holds still
    # the policy learns which commands the envs received: the hold's, not its own +x
    torch.testing.assert_close(inner.received[-1][0], at_hold)
    torch.testing.assert_close(torch.stack(inner.received[1:-1])[:, 0], torch.stack(actions))


def test_with_a_goal_the_hold_carries_to_the_goal_and_lowers_over_it():
    scaffold = task_scaffold("UR5eDynamicOps-v1")
    latch, goal = torch.tensor([[0.0, 0.0, 0.03]]), torch.tensor([[0.2, -0.1, 0.02]])
    waited = torch.tensor([HOLD_WAIT_STEPS])
    far = scaffold.hold_target(latch, waited, torch.tensor([[0.0, 0.0, 0.1]]), goal)
    torch.testing.assert_close(far, torch.tensor([[0.2, -0.1, 0.03 + scaffold.hold_lift]]))
    over = scaffold.hold_target(latch, waited, torch.tensor([[0.2 + PLACE_RADIUS / 2, -0.1, 0.15]]), goal)
    torch.testing.assert_close(over, torch.tensor([[0.2, -0.1, 0.03]]))  # lower to the place height
    closing = scaffold.hold_target(latch, torch.tensor([1]), torch.tensor([[0.0, 0.0, 0.1]]), goal)
    torch.testing.assert_close(closing, latch)
    with pytest.raises(ValueError, match="goal_position"):
        scaffold.hold_target(latch, waited, latch)


def test_each_task_states_its_scaffold_and_a_part_it_does_not_provide_is_refused_naming_what_it_offers():
    assert task_scaffold("UR5eGrasp-v1").parts == ("hold", "target_position")
    assert task_scaffold("UR5ePegInsertion-v1").parts == ("target_position", "target_yaw_error")
    assert task_scaffold("UR5eDynamicOps-v1").parts == ("hold", "goal", "target_position")
    with pytest.raises(ValueError, match=r"UR5eGrasp-v1 provides no goal .*offers: hold, target_position"):
        check_config(TrainConfig(scaffold_parts=("hold", "goal")))
    assert run_scaffold(TrainConfig(scaffold_parts=("hold",))).labels == ()
    assert task_scaffold("UR5ePegInsertion-v1").yaw_period == pytest.approx(math.pi / 2)  # the square's symmetry
    without_yaw = TrainConfig(task="UR5ePegInsertion-v1", scaffold_parts=("target_position",))
    assert run_scaffold(without_yaw).yaw_period == 0.0 and policy_fields(without_yaw)["yaw_period"] == 0.0
    assert run_scaffold(TrainConfig(no_scaffold=True)) is None


def test_a_run_without_the_scaffold_trains_on_no_label_and_no_latch():
    steps = TensorDict(observation=TensorDict(hold_latched=torch.zeros(4, dtype=torch.bool),
                                              hold_position=torch.zeros(4, 3), hold_steps=torch.zeros(4),
                                              qpos=torch.zeros(4, 8), batch_size=[4]),
                       target_position=torch.zeros(4, 3), target_yaw_error=torch.zeros(4), batch_size=[4])
    bare = scaffold_batch(steps, None)
    assert "target_position" not in bare.keys() and "target_yaw_error" not in bare.keys()
    assert not set(LATCH_KEYS) & set(bare["observation"].keys())
    grasp = scaffold_batch(steps, task_scaffold("UR5eGrasp-v1"))
    assert "target_position" in grasp.keys() and "target_yaw_error" not in grasp.keys()
    assert set(LATCH_KEYS) <= set(grasp["observation"].keys())


@pytest.mark.parametrize("task", TASK_IDS)
def test_every_learned_method_gets_the_same_scaffold_and_the_same_inputs(task):
    inputs, scaffolds = {}, {}
    for method in OFFLINE:
        config = TrainConfig(task=task, method=method)
        policy_config = method_config(method, **policy_fields(config))
        policy, actor = build_actor(config, policy_config, run_scaffold(config))
        assert isinstance(actor, ScaffoldedPolicy) and actor.policy is policy
        inputs[method], scaffolds[method] = set(policy.required_keys), actor.scaffold
        # the yaw label, where the task gives it, supervises a head of every method
        assert (policy.yaw_head is not None) == (task == "UR5ePegInsertion-v1"), method
    assert len({frozenset(keys) for keys in inputs.values()}) == 1, inputs
    assert len(set(scaffolds.values())) == 1
    assert ("goal_position" in next(iter(inputs.values()))) == (task == "UR5eDynamicOps-v1")


def test_bvcf_holds_no_task_switch_and_imports_nothing_from_the_experts():
    for path in sorted((ROOT / "bvcf" / "model").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
                assert not any("experts" in name or "tasks" in name for name in names), (path.name, names)
    fields = {f.name for f in dataclasses.fields(METHODS["bvcf"][0])}
    assert not fields & {"hold_latch", "yaw_servo_period", "refine_target", "goal_keypoints", "approach_anchor",
                         "hold_wait", "binary_gripper"}


def test_a_checkpoint_from_before_the_scaffold_is_refused_saying_how_to_retrain(tmp_path):
    from bvcf.checkpoint import CheckpointError, atomic_save, load_policy

    policy = build_policy("dvs", method_config("dvs"))
    path = tmp_path / "checkpoint.pt"
    atomic_save(dict(identity=dict(method="dvs", task="UR5eGrasp-v1", camera_size=32, policy={}),
                     model=policy.state_dict(), step=1), path)
    with pytest.raises(CheckpointError, match="retrain it: python -m bvcf.train --method dvs --task UR5eGrasp-v1"):
        load_policy(path)
