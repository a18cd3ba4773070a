"""The privileged experts under action delay: a servo that does not overshoot, success at `strong`, re-grasps."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import bvcf  # noqa: F401
from bvcf.tasks import TASK_IDS
from bvcf.tasks.experts import EXPERTS, run_expert_episode
from bvcf.tasks.experts.pick_place import ABOVE, CLOSE, DESCEND, HOLD, LIFT_UP, OPEN, RETREAT


def _approach(delay: int, predict: bool, seed: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """TCP positions of the grasp expert's first phase (servo to a fixed point above a resting object),
    and that point."""
    env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="none",
                   action_delay_steps=delay)
    expert = EXPERTS["UR5eGrasp-v1"](env)
    if not predict:  # the servo as it was: on the measured pose, as if nothing were in flight
        expert.in_flight.motion = lambda: (torch.zeros(1, 3), torch.zeros(1))
    env.reset(seed=seed)
    expert.reset()
    u = env.unwrapped
    target = u.obj.pose.p[0].clone()
    target[2] += 0.1  # APPROACH_HEIGHT
    positions = [u.agent.tcp_pose.p[0].clone()]
    for _ in range(40):
        env.step(expert.act())
        positions.append(u.agent.tcp_pose.p[0].clone())
        if int(expert.phase[0]) != ABOVE:
            break
    for _ in range(2 * delay + 4):  # let what is in flight arrive
        env.step(torch.tensor([[0, 0, 0, 0, 0, 0, 1.0]]))
        positions.append(u.agent.tcp_pose.p[0].clone())
    env.close()
    return torch.stack(positions), target


def overshoot(positions: torch.Tensor, target: torch.Tensor) -> float:
    """How far (m) past the target, along each axis with a start error over 1 cm, the TCP went."""
    error = target - positions
    start = error[0]
    moving = start.abs() > 0.01
    beyond = -(error[:, moving] * start[moving].sign())
    return float(beyond.max().clamp(min=0))


@pytest.mark.parametrize("delay", [1, 2])
def test_the_translation_servo_converges_without_overshoot_under_delay(delay):
    positions, target = _approach(delay, predict=True)
    assert float(torch.linalg.norm(positions[-1, :2] - target[:2])) < 0.006
    assert overshoot(positions, target) < 0.001


def test_without_the_prediction_the_delayed_servo_overshoots():
    positions, target = _approach(2, predict=False)
    assert overshoot(positions, target) > 0.001  # what the prediction removes


@pytest.mark.parametrize("task", TASK_IDS)
def test_the_expert_succeeds_at_strong(task):
    env = gym.make(task, obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="strong")
    expert = EXPERTS[task](env)
    outcomes = [bool(run_expert_episode(env, expert, seed)["success"][0]) for seed in (0, 1, 2)]
    env.close()
    assert all(outcomes), outcomes


def test_the_grasp_expert_grasps_again_when_the_object_leaves_its_jaws():
    env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="none")
    expert = EXPERTS["UR5eGrasp-v1"](env)
    env.reset(seed=3)
    expert.reset()
    u = env.unwrapped
    for _ in range(120):
        env.step(expert.act())
        if int(expert.phase[0]) == HOLD:
            break
    assert int(expert.phase[0]) == HOLD
    # knock the object out of the jaws: put it back on the table, away from the gripper
    pose = u.obj.pose.raw_pose.clone()
    pose[0, :2] += torch.tensor([0.05, 0.0])
    pose[0, 2] = float(u.object_half_heights[0]) + 0.002
    u.obj.set_pose(pose)
    u.obj.set_linear_velocity(torch.zeros(1, 3))
    phases = []
    success = False
    for _ in range(160):
        *_, info = env.step(expert.act())
        phases.append(int(expert.phase[0]))
        success = bool(info["success"][0])
        if success:
            break
    env.close()
    assert ABOVE in phases and DESCEND in phases and LIFT_UP in phases and success


@pytest.mark.parametrize("slide", [0.0, 0.02, 0.05])
def test_the_pick_place_expert_grasps_a_released_object_again_where_it_lies(slide):
    """After each place the open jaws centre on the object where it lies and close on it again, without rising
    (a rise and second descent puts open jaws around the object twice, which a learner cannot tell apart), also
    when it lies 2 cm across from them; an object 5 cm away is approached from above again."""
    env = gym.make("UR5eDynamicOps-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="none")
    expert = EXPERTS["UR5eDynamicOps-v1"](env)
    env.reset(seed=0)
    expert.reset()
    u = env.unwrapped
    phases, heights = [], []
    to_slide = slide > 0
    for _ in range(400):
        if to_slide and int(expert.phase[0]) == OPEN and not u.agent.is_grasping(u.obj)[0] and OPEN in phases[-1:]:
            pose = u.obj.pose.raw_pose.clone()  # slide the released object across the open jaws
            pose[0, 0] += slide
            u.obj.set_pose(pose)
            to_slide = False
        phases.append(int(expert.phase[0]))
        heights.append(float(u.agent.tcp_pose.p[0, 2]))
        *_, info = env.step(expert.act())
        if bool(info["success"][0]):
            break
    env.close()
    assert bool(info["success"][0])
    first_open = phases.index(OPEN)
    after = phases[first_open:]
    next_phase = next(p for p in after if p != OPEN)
    if slide < 0.03:
        assert next_phase == DESCEND and RETREAT not in phases
        closes = first_open + after.index(CLOSE)
        assert max(heights[first_open:closes + 1]) - min(heights[first_open:closes + 1]) < 0.01
    else:
        assert next_phase == RETREAT and ABOVE in after and DESCEND in after


def test_the_expert_is_a_reference_row_of_table_1(tmp_path):
    from bvcf.evaluate import EvaluateConfig, evaluate

    results = evaluate(EvaluateConfig(methods=("expert", "ibvs"), tasks=("UR5eGrasp-v1",), levels=("none",),
                                      trials=2, runs=tmp_path, out=tmp_path / "out", camera_size=32, record=False))
    expert = [t for t in results["trials"] if t["method"] == "expert"]
    assert len(expert) == 2 and all(t["success"] for t in expert)
    # the trajectory error is time-aligned to the expert's own trajectory on each seed: about 0 for the expert
    assert all(t["trajectory_error"] < 10.0 for t in expert)
    assert all(t["trajectory_error"] > 0.0 and "path_deviation" in t for t in results["trials"] if t["method"] == "ibvs")
    table = (tmp_path / "out" / "table1.md").read_text()
    row = next(line for line in table.splitlines() if "privileged expert" in line)
    assert "(not compared)" in row and "100 [" in row


def test_the_grasp_experts_label_keeps_its_direction_while_a_policy_turns_the_jaws_away():
    """As a DAgger labeller the expert meets jaws a policy turned: its yaw command must point back to one
    target, not flip between +-full rate where the jaws pass a quarter turn off the object."""
    import gymnasium as gym

    from bvcf.tasks.experts import EXPERTS

    env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", objects=("bar",))
    env.reset(seed=3)
    expert = EXPERTS["UR5eGrasp-v1"](env)
    expert.reset()
    signs = [float(torch.sign(expert.act()[0, 5]))]
    turning = torch.zeros(1, 7)
    turning[0, 5], turning[0, 6] = -signs[0], 1.0  # the policy turns the jaws away, at full rate (0.1 rad a step)
    for _ in range(15):  # 1.5 rad: past the quarter turn, short of a half turn
        env.step(turning)
        signs.append(float(torch.sign(expert.act()[0, 5])))
    env.close()
    assert len({s for s in signs if s != 0}) == 1, signs


def _learner_that_never_turns(follow_state: bool, seed: int = 2) -> tuple[list[float], bool]:
    """A learner that executes the grasp labeller's labels without their rotation, on an object turned
    0.04 rad from the jaws (inside the labeller's funnel, outside the expert's own 0.03 rad alignment).
    Returns the gripper labels and whether the episode succeeded."""
    from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_quaternion

    from bvcf.tasks.experts.pick_place import gripper_yaw

    env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="none",
                   objects=("cube_small",))
    env.reset(seed=seed)
    u = env.unwrapped
    pose = u.obj.pose.raw_pose.clone()
    yaw = float(gripper_yaw(u.agent.tcp_pose.q)[0]) + 0.04  # the yaw the expert aligns the jaws to, 0.04 off
    pose[0, 3:] = axis_angle_to_quaternion(torch.tensor([[0.0, 0.0, yaw]]))[0]
    u.obj.set_pose(pose)
    expert = EXPERTS["UR5eGrasp-v1"](env, follow_state=follow_state)
    expert.reset()
    gripper, success = [], False
    for _ in range(100):
        label = expert.act()
        gripper.append(float(label[0, 6]))
        executed = label.clone()
        executed[0, 3:6] = 0.0  # the learner never turns the jaws
        *_, info = env.step(executed)
        success = bool(info["success"][0])
        if success:
            break
    env.close()
    return gripper, success


def test_a_labeller_that_follows_the_state_closes_where_the_learner_brings_the_jaws():
    """DAgger's labeller meets states its own timeline never reaches: the learner descends with the jaws a
    little off the object's yaw. Following the state it labels the close, the lift and the hold; the expert's
    own phase machine waits above the object for an alignment that never comes and labels 'open' throughout."""
    own_timeline, stuck = _learner_that_never_turns(follow_state=False)
    assert min(own_timeline) > 0 and not stuck
    following, success = _learner_that_never_turns(follow_state=True)
    assert min(following) < 0 and success


@pytest.mark.parametrize("follow_state", [False, True])
def test_the_peg_labeller_that_follows_the_state_descends_where_the_learner_lines_the_peg_up(follow_state):
    """The learner never turns the peg, which meets a hole turned 0.03 rad from it: inside the labeller's
    funnel (FOLLOW_YAW), outside the expert's own 0.02 rad. Following the state, the labels insert the peg; the
    expert's own timeline holds it above the hole to the time limit."""
    from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_quaternion

    from bvcf.tasks.experts.pick_place import object_yaw

    env = gym.make("UR5ePegInsertion-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="none")
    env.reset(seed=1)
    u = env.unwrapped
    pose = u.fixture.pose.raw_pose.clone()
    pose[0, 3:] = axis_angle_to_quaternion(torch.tensor([[0.0, 0.0, float(object_yaw(u.peg.pose.q)[0]) + 0.03]]))[0]
    u.fixture.set_pose(pose)
    expert = EXPERTS["UR5ePegInsertion-v1"](env, follow_state=follow_state)
    expert.reset()
    success = False
    for _ in range(100):
        executed = expert.act().clone()
        executed[0, 3:6] = 0.0
        *_, info = env.step(executed)
        success = bool(info["success"][0])
        if success:
            break
    env.close()
    assert success == follow_state


@pytest.mark.parametrize("beside", [0.0015, 0.004])
def test_the_peg_labeller_that_follows_the_state_lifts_a_peg_off_the_rim_and_centres_it_before_descending(beside):
    """The learner lowers the peg straight down beside the hole's axis, 1.5 mm (inside the descent funnel,
    outside the 1 mm clearance) or 4 mm (outside the funnel), until the peg sits on the rim: the labeller that
    follows the state labels a lift of a few mm and a move towards the axis there, neither a push on the rim nor
    the climb back to the approach height, and its labels then insert the peg."""
    from bvcf.tasks.experts.peg_insertion import RIM_HOVER
    from bvcf.tasks.peg_insertion import HOLE_DEPTH

    env = gym.make("UR5ePegInsertion-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="none")
    env.reset(seed=1)
    u = env.unwrapped
    expert = EXPERTS["UR5ePegInsertion-v1"](env)
    expert.reset()
    for _ in range(100):  # the expert's own line-up above the hole
        env.step(expert.act())
        if int(expert.phase[0]) == 1:
            break
    pose = u.fixture.pose.raw_pose.clone()
    pose[0, 0] += beside
    u.fixture.set_pose(pose)
    down = torch.zeros(1, 7)
    down[0, 2], down[0, 6] = -0.004 / expert.pos_scale, -1.0
    for _ in range(20):  # down to the rim, where the peg stops
        env.step(down)
        if float(u.peg_tip()[0, 2]) < HOLE_DEPTH + 0.001:
            break
    env.step(down)  # one more: the rim holds the peg up
    tip = u.peg_tip()[0]
    assert HOLE_DEPTH - 0.001 < float(tip[2]) < HOLE_DEPTH + 0.001  # on the rim, not in the hole
    labeller = EXPERTS["UR5ePegInsertion-v1"](env, follow_state=True)
    labeller.reset()
    label = labeller.act()[0] * labeller.pos_scale
    towards_axis = u.fixture.pose.p[0, :2] - tip[:2]
    assert float(label[2]) > 0 and float(label[:2] @ towards_axis) > 0
    assert float(label[2]) <= RIM_HOVER + 0.002  # a lift off the rim, not the climb back to the approach height
    success = False
    for _ in range(60):
        *_, info = env.step(labeller.act())
        success = bool(info["success"][0])
        if success:
            break
    env.close()
    assert success


def test_a_labeller_that_follows_the_state_centres_low_jaws_beside_the_object_and_lifts_far_ones():
    """The learner brings the jaws 2 cm above the object's centre but 12 mm beside it: the labeller that follows
    the state labels a move across towards it at that height, jaws open, not a climb back to the approach height
    (which taught a learner to hover above objects it would have grasped); jaws 5 cm beside it go up first."""
    env = gym.make("UR5eGrasp-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose", disturbance="none",
                   objects=("cube_small",))
    env.reset(seed=3)
    u = env.unwrapped
    expert = EXPERTS["UR5eGrasp-v1"](env)
    expert.reset()
    for _ in range(100):  # the expert's own descent, until its jaws are 2 cm above the object's centre
        env.step(expert.act())
        if float(u.agent.tcp_pose.p[0, 2] - u.obj.pose.p[0, 2]) < 0.02:
            break
    labels = {}
    for offset in (0.012, 0.05):
        pose = u.obj.pose.raw_pose.clone()
        pose[0, :2] = u.agent.tcp_pose.p[0, :2] + torch.tensor([offset, 0.0])
        u.obj.set_pose(pose)
        labeller = EXPERTS["UR5eGrasp-v1"](env, follow_state=True)
        labeller.reset()
        labels[offset] = labeller.act()[0]
    env.close()
    near, far = labels[0.012], labels[0.05]
    assert abs(float(near[2])) < 0.05 and float(near[0]) > 0.02 and float(near[6]) > 0
    assert float(far[2]) > 0.2 and float(far[6]) > 0
