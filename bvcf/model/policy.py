"""The BVCF policy: perception -> control -> UAAF -> GAT-TF -> action, and its composite loss (eq. 18-23).

Observations are a TensorDict with the keys of :data:`OBS_KEYS` (what
:mod:`bvcf.envs` produces), batched (B,) for ``act`` and (B, T) time windows
for ``loss``. The action is the task controller's normalised
``pd_ee_delta_pose`` command (3 translation, 3 rotation, gripper): the
translation is the control branch's velocity command ``v_cmd`` (servoing to
the visual target) over one control step, plus the head's correction from
the fused GAT-TF state; rotation and gripper come from the head.

The hold (a departure from the paper, which does not say how a policy holds
still): once the policy has commanded the gripper closed, it is *latched*
(:mod:`.hold`) and the control branch servoes to a world-frame point, the
TCP position where the latch began plus a learned offset (the lift),
instead of the visual target, which moves with the hand. While latched the
head's translation and rotation corrections and the visual term of eq. 11
are off, so the arm settles on that point with the servo's restoring force
and holds still. Where the task gives a goal (UR5eDynamicOps-v1), the latched
target moves on to it after the jaws have closed, and the gripper's opening
there ends the latch (``BVCFConfig.goal``). Proprioceptive and F/T inputs of the encoders are
normalised with the demonstrations' statistics (``fit_to_data``).

Loss (eq. 18): L = L_task + lambda_1 L_stab + lambda_2 L_recon, where
- L_task (eq. 19) compares what the fused state decodes to with the
  demonstrated motion x_d: the squared error of the action, plus the
  Gaussian negative log-likelihood of the demonstrated TCP velocity under the
  control branch's command v_cmd and its covariance Sigma_c (which is how
  Sigma_c of eq. 12 is learned), plus, where the demonstrations record the
  task's target (``target_position``: the object, the hole), the squared
  error of the visual target estimate that the control branch servoes to;
- L_stab (eq. 20) = max(0, Vdot + eta ||s||) (eta only outside the boundary
  layer), with Vdot the discrete change of V over one step of the nominal
  model when the arm executes the fused action (see :mod:`.control`). The
  target is detached inside L_stab: the hinge constrains the action, and
  cannot be met by moving the target the surface is built on;
- L_recon (eq. 21) = ||I_t - I_hat_t||^2 of a decoder from the visual
  feature maps to the RGB-D image at 1/4 resolution.
The visual target x_d that the control branch servoes to comes from the
keypoints, so L_task and L_stab reach theta_v through the control path
(eq. 22) unless ``e2e=False``, which detaches every visual output before it
meets the control branch, the fusion or the head (only L_recon trains vision).
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from bvcf.agents.ur5e.kinematics import position_jacobian

from bvcf.data.normalization import ObservationNormalizer
from bvcf.envs import ACTION_DIM, GOAL_SIZE, OBS_KEYS, state_size  # noqa: F401  (OBS_KEYS: the keys it requires)
from bvcf.layers import weighted_action_error
from bvcf.policy import Policy, register_policy
from bvcf.tasks.experts.pick_place import FEEDBACK_GAIN as YAW_FEEDBACK_GAIN  # the experts' servo gain
from bvcf.tasks.experts.pick_place import object_yaw  # a frame's heading: the yaw of its x axis

from .control import SlidingModeImpedance, lyapunov, lyapunov_hinge, visual_error_correction, wrench_to_world
from .fusion import UAAF
from .gat_tf import GATTemporalFusion
from .hold import step_latch
from .perception import VisualPerception, normalize_pixels



GOAL_LIFT_RANGE = 0.2
"""m: the most the carry may rise above the latch point"""

REFINE_UNIT = 0.01
"""m per unit of the refinement head's output"""


def heading_to_world(offset: torch.Tensor, quaternion: torch.Tensor) -> torch.Tensor:
    """(B, 2) horizontal offsets in the heading frame of the given orientation (its x axis' yaw) -> world x, y."""
    angle = object_yaw(quaternion)
    cos, sin = angle.cos(), angle.sin()
    return torch.stack([cos * offset[:, 0] - sin * offset[:, 1], sin * offset[:, 0] + cos * offset[:, 1]], -1)


@dataclass
class BVCFConfig:
    num_keypoints: int = 16
    channels: int = 32
    feature_dim: int = 64
    heads: int = 4
    head_dim: int = 16
    hidden: int = 128
    beta: float = 1.0
    """UAAF temperature (eq. 13)"""
    lambda_1: float = 0.1
    """weight of L_stab (eq. 18)"""
    lambda_2: float = 0.1
    """weight of L_recon (eq. 18)"""
    eta: float = 0.05
    """Lyapunov decrease rate of eq. 4 / 20"""
    fusion: str = "uncertainty"
    """how vision and control are weighted (bvcf.model.fusion): ``uncertainty`` is UAAF (eq. 13-14); ``equal``
    fixes w_v = w_c = 1/2 (the no-UAAF ablation); ``learned`` is one learned, input-independent w_v (the static
    attention fusion baseline)"""
    gat_tf: bool = True
    e2e: bool = True
    control_dt: float = 0.05
    """s per control step"""
    pos_scale: float = 0.1
    """m per unit of the normalised translation action"""
    translation_weight: float = 10.0
    """weight of the translation dimensions in L_task's action error: a 1 cm step error (0.1) then
    costs about what a 0.3 error of the gripper command does"""
    memory: int = 8
    """steps the LSTM sees in ``act``, from a zero state, as in the training windows"""
    impedance_yield: float = 0.0
    """m: the most a contact force (beyond 5 N, in the world frame) may move the impedance target (eq. 8); 0
    turns it off. Measured on UR5eGrasp-v1 (python -m bvcf.train, 100 held-out seeds): 0.005 gave 69/100,
    unbounded 52/100, off 89/100"""
    lateral_offset: float = 0.2
    """m: the most the learned target offset may move x_d across (x and y) from the visual target x_v (0: the
    servo aims straight above the estimate). Measured with python -m bvcf.train on 100 held-out seeds: 0 gave
    about 59/100 grasps against 82-89/100 at 0.2 (the estimate is biased, the offset corrects it), and 0/71
    peg insertions as at 0.2"""
    hold_latch: bool = False
    """after the gripper closes, servo to a world-frame point latched there (see the module docstring); on for
    tasks that end holding the object still (``ends_holding``: UR5eGrasp-v1) and, with ``goal``, for the
    pick-and-place of UR5eDynamicOps-v1"""
    goal: bool = False
    """the task gives a goal position (``goal_position``: where the held object goes, UR5eDynamicOps-v1). It is
    an input of the proprioceptive node, relative to the TCP, and, with ``hold_latch``, the latched target
    moves on to it: after the hold wait the arm servoes to the goal's horizontal position at a height above
    the latch point that ``goal_lift`` learns from where the goal is (carry high, lower over it). Measured on
    UR5eDynamicOps-v1 (python -m bvcf.train, 100 held-out seeds): 86/100 (250 demonstrations, 50 epochs, of
    the expert that grasps a released object again where it lies); 37/100 on the same budget when the expert
    rose and came down on it again. With that expert, the height above the goal instead (so that jaws
    closed again in the air do not latch the floor up there) gave 0/100 (400 demonstrations, 25 epochs) and
    17/100 (250, 50, with ``goal_keypoints``). The keypoints estimate the object to pick (see
    ``goal_keypoints``); the goal is the task's specification, as ManiSkill's PickCube-v1 gives its
    ``goal_pos`` (a departure from the paper, whose x_d is always visual)"""
    goal_keypoints: bool = False
    """with ``goal``: each keypoint's weight in the target estimate also depends on its distance to the goal
    (``goal_keypoint``, learned, no effect at initialisation). The goal's marker is a salient spot where the
    object never is before it is carried there; without this, in the missed picks of UR5eDynamicOps-v1 (49 of
    63 failures of the 250-demonstration run) the estimate lay 52 mm from the object (median) and, at the
    next close, on the marker. Measured with the carry's height above the goal (250 demonstrations, 50
    epochs, 100 held-out seeds): 17/100, against 37/100 with neither change; off by default"""
    yaw_servo_period: float = 0.0
    """> 0: the rotation about the vertical is a servo on a visual estimate of the turn the held body needs,
    modulo this period (UR5ePegInsertion-v1: pi/2, the square peg's symmetry), learned against the turn the
    demonstrations' recorded states give (see ``yaw_head``); 0: the head's rotation alone"""
    rot_scale: float = 0.1
    """rad per unit of the normalised rotation action"""
    binary_gripper: bool = False
    """``act`` executes the side of 0 the gripper output is on (the demonstrations' command is +1 or -1); off,
    the output itself, which closes the jaws part way between. Measured on one UR5eGrasp-v1 checkpoint
    (python -m bvcf.train, 100 held-out seeds): 73/100 on, 91/100 off; on, it never closed on the cylinder
    (0/11), whose 44 mm the partly closed jaws of an output near 0 still grasp"""
    hold_wait: int = 6
    """latched steps at the latch point before the target rises by the learned hold offset: the gripper's
    closing time, which the expert waits out before lifting (its CLOSE_STEPS)"""
    refine_target: bool = False
    """for tasks whose held body must meet the target within a millimetre (``visual_held_actor``:
    UR5ePegInsertion-v1, 1 mm of clearance a side). The target's horizontal position is the keypoints' world
    estimate plus a correction that ``refine_head`` regresses, in the TCP's heading frame, from the keypoints
    and features, trained with a Huber loss in millimetres against the TCP position that puts the held body's
    working point on the target (``held_target_position``: the peg tilts in the jaws by about 2 mm at its tip,
    more than the clearance). The camera and the peg move with the TCP, so where the hole appears against the
    peg tells what is left to do, free of the depth and extrinsics of the back-projection. The horizontal
    motion is then the servo's alone: no learned lateral offset, no head correction and no visual term of
    eq. 11 across (a departure from eq. 11, measured: the head's correction drifted the arm 2 mm a step at
    the rim while the estimate was within 2 mm; and with the world estimate alone it missed by 2.6 mm median).
    (A head regressing the whole offset from the TCP learned the millimetres near the hole and not the
    5-10 cm of the approach: 0/100.)"""
    refine_weight: float = 0.01
    """weight of the refined target's Huber loss, in mm (1 mm beta): a 1 mm miss costs 0.005"""
    approach_anchor: float = 0.0
    """m (> 0): while the TCP is less than this high above the target estimate, ``act`` servoes to the estimate
    it last made from higher up, instead of the current one (0: always the current one). The wrist camera
    sees the object whole from above and loses it between the fingers close up: in the recorded held-out
    picks of UR5eDynamicOps-v1 the estimate was 3-5 mm off at 7-15 cm above the object and 20-36 mm off in
    the last 2 cm, where the arm followed it beside the object. The anchor is dropped while the gripper is
    closed (the object moves with it) and taken again from above. Training windows servo to the current
    estimate (the anchor is memory of ``act``, as the LSTM's window is). Measured on the 37/100 checkpoint of
    that task (its first 30 held-out seeds): 11/30 at 0.07 m and 9/30 at 0.05, against 11/30 off; its missed
    picks were arms that reached the object and then waited there with open jaws, drifting, which the
    anchor does not change (see the pick-and-place expert's regrasp)"""


@dataclass
class StaticAttentionConfig(BVCFConfig):
    """The static attention fusion baseline: BVCF's encoders and control branch, one learned fusion weight
    for every input (no uncertainty weighting), no temporal graph (a concatenation MLP, no LSTM)."""

    fusion: str = "learned"
    gat_tf: bool = False


@register_policy("static_attention", StaticAttentionConfig)
@register_policy("bvcf", BVCFConfig)
class BVCFPolicy(Policy):
    required_keys = OBS_KEYS

    def __init__(self, config: Optional[BVCFConfig] = None):
        super().__init__()
        self.config = c = config or BVCFConfig()
        self.perception = VisualPerception(c.num_keypoints, c.channels, c.feature_dim)
        self.target_weights = nn.Linear(c.feature_dim, c.num_keypoints)
        # where to go relative to the target depends on the phase, which the arm and gripper state tell
        self.target_offset = nn.Sequential(nn.Linear(c.feature_dim + state_size(("qpos", "tcp_pose")), c.feature_dim), nn.ReLU(),
                                           nn.Linear(c.feature_dim, 3))
        self.desired_features = nn.Parameter(torch.zeros(c.num_keypoints, 2))  # s_v* of eq. 11
        self.control = SlidingModeImpedance(dt=c.control_dt, feature_dim=c.feature_dim, max_yield=c.impedance_yield)
        control_dim = 3 + 3 + 3 + 1  # u, s, e_f, V
        self.uaaf = UAAF(c.feature_dim, control_dim, c.feature_dim, c.beta, mode=c.fusion)
        joint_inputs = state_size(("qpos", "qvel", "tcp_pose")) + (GOAL_SIZE if c.goal else 0)
        self.joint_encoder = nn.Sequential(nn.Linear(joint_inputs, c.feature_dim), nn.ReLU(), nn.Linear(c.feature_dim, c.feature_dim))
        self.force_encoder = nn.Sequential(nn.Linear(state_size(("ft_wrench",)), c.feature_dim), nn.ReLU(), nn.Linear(c.feature_dim, c.feature_dim))
        self.temporal = GATTemporalFusion(c.feature_dim, 4, c.heads, c.head_dim, c.hidden, enabled=c.gat_tf)
        self.head = nn.Sequential(nn.Linear(c.hidden + c.feature_dim, c.hidden), nn.ReLU(), nn.Linear(c.hidden, ACTION_DIM))
        self.decoder = nn.Sequential(nn.Conv2d(c.channels, c.channels, 3, padding=1), nn.ReLU(), nn.Conv2d(c.channels, 4, 1))
        self.normalizer = ObservationNormalizer()
        self.hold_offset = nn.Parameter(torch.zeros(3))  # the latched point's offset: the lift
        # the turn estimate as (cos, sin) of k times the angle, k = 2 pi / period: continuous across the symmetry
        self.yaw_head = nn.Linear(c.feature_dim, 2) if c.yaw_servo_period > 0 else None
        # the correction of the target's horizontal position in the TCP's heading frame, in cm
        self.refine_head = nn.Sequential(nn.Linear(c.feature_dim + 3 * c.num_keypoints, c.feature_dim), nn.ReLU(),
                                         nn.Linear(c.feature_dim, 2)) if c.refine_target else None
        # the carry's height above the latch point from the goal's horizontal offset and the height risen so far
        self.goal_lift = nn.Sequential(nn.Linear(3, c.feature_dim), nn.ReLU(), nn.Linear(c.feature_dim, 1)) \
            if c.goal and c.hold_latch else None
        if self.goal_lift is not None:
            with torch.no_grad():  # start carrying at the expert's lift, 12 cm
                self.goal_lift[-1].bias.fill_(math.atanh(0.12 / GOAL_LIFT_RANGE))
        # how far a keypoint is from the goal moves its weight in the target estimate (none at first)
        self.goal_keypoint = nn.Sequential(nn.Linear(1, 16), nn.ReLU(), nn.Linear(16, 1)) \
            if c.goal and c.goal_keypoints else None
        if self.goal_keypoint is not None:
            with torch.no_grad():
                self.goal_keypoint[-1].weight.zero_()
                self.goal_keypoint[-1].bias.zero_()
        if c.goal:
            self.required_keys = OBS_KEYS + ("goal_position",)
        self._latched: Optional[torch.Tensor] = None  # (B,) bool
        self._latch_point: Optional[torch.Tensor] = None  # (B, 3)
        self._latch_steps: Optional[torch.Tensor] = None  # (B,) steps latched so far
        self._last_gripper: Optional[torch.Tensor] = None  # (B,) the previous gripper command
        self._anchor: Optional[torch.Tensor] = None  # (B, 3) the target estimate last made from above
        self._anchor_valid: Optional[torch.Tensor] = None  # (B,) bool
        self._history: Optional[torch.Tensor] = None  # (B, memory, .): the last steps' inputs of the LSTM
        self._count: Optional[torch.Tensor] = None  # (B,) steps held since the env's reset
        self._compiled_graph = None  # act's per-step graph, once compile_inference has compiled it

    # one time step, flattened over (B*T) ---------------------------------------
    def _step_features(self, obs: TensorDict) -> dict:
        c = self.config
        per = self.perception(obs["rgb"], obs["depth"], obs["intrinsic"], obs["extrinsic"])
        detach = (lambda t: t.detach()) if not c.e2e else (lambda t: t)
        features = detach(per.features)
        logits = self.target_weights(features)
        if self.goal_keypoint is not None:  # each keypoint's horizontal distance to the goal, in dm
            away = torch.linalg.norm(detach(per.keypoints_world)[..., :2] - obs["goal_position"][:, None, :2].float(),
                                     dim=-1, keepdim=True) * 10.0
            logits = logits + self.goal_keypoint(away)[..., 0]
        weights = torch.softmax(logits, -1)
        estimate = (weights[..., None] * detach(per.keypoints_world)).sum(1)  # x_v: where vision puts the target
        tcp = obs["tcp_pose"].float()
        qpos, qvel = obs["qpos"].float(), obs["qvel"].float()
        arm = self.normalizer.cat(obs, ("qpos", "tcp_pose"))
        offset = torch.tanh(self.target_offset(torch.cat([features, arm], -1)))
        lateral = c.lateral_offset
        if self.refine_head is not None:
            size = float(max(obs["rgb"].shape[-3:-1]))
            cues = torch.cat([features, detach(per.keypoints_pixel).flatten(1) / size, detach(per.keypoint_depth)], -1)
            correction_xy = heading_to_world(self.refine_head(cues) * REFINE_UNIT, tcp[:, 3:7])
            estimate = torch.cat([estimate[:, :2] + correction_xy, estimate[:, 2:]], -1)
            lateral = 0.0
        if "approach_anchored" in obs.keys():  # act's memory: the estimate last made from higher up
            estimate = torch.where(obs["approach_anchored"].reshape(-1, 1).bool(), obs["approach_anchor"].float(),
                                   estimate)
        reach = offset.new_tensor([lateral, lateral, 0.2])
        target = estimate + reach * offset  # x_d the control branch servoes to: up to 20 cm above the target
        latched = self._latch_of(obs)
        if latched is not None:
            target = torch.where(latched[:, None], self._latched_target(obs, tcp), target)
        x_dot = (position_jacobian(qpos[:, :6]).float() @ qvel[:, :6, None])[..., 0]
        force = obs["ft_wrench"].float()
        force_world = wrench_to_world(force[:, :3], tcp[:, 3:7])
        rotation_wc = obs["extrinsic"][:, :, :3].float().transpose(1, 2)
        normalized = normalize_pixels(detach(per.keypoints_pixel), obs["intrinsic"].float())
        correction = visual_error_correction(normalized, torch.tanh(self.desired_features).expand_as(normalized),
                                             detach(per.keypoint_depth), rotation_wc)
        # the correction is a small servo term: bound it to the scale of the workspace
        correction = 0.05 * torch.tanh(correction / 0.05)
        if latched is not None:
            correction = correction * (~latched[:, None]).float()
        correction = self._vertical_only(correction)
        ctrl = self.control(tcp[:, :3], x_dot, target, force_world, correction)
        control_state = torch.cat([ctrl.u, ctrl.s, ctrl.e_f, ctrl.V[:, None]], -1)
        x_f, x_v, x_c, w_v, w_c = self.uaaf(features, control_state, detach(per.sigma_v), ctrl.sigma_c)
        proprio = self.normalizer.cat(obs, ("qpos", "qvel", "tcp_pose"))
        if c.goal:  # in dm from the TCP
            proprio = torch.cat([proprio, (obs["goal_position"].float() - tcp[:, :3]) * 10.0], -1)
        joint = self.joint_encoder(proprio)
        wrench = self.force_encoder(self.normalizer("ft_wrench", force))
        nodes = torch.stack([2 * w_v[:, None] * x_v, joint, wrench, 2 * w_c[:, None] * x_c], 1)
        yaw_vector = yaw_turn = None
        if self.yaw_head is not None:
            yaw_vector = self.yaw_head(features)
            yaw_turn = torch.atan2(yaw_vector[:, 1], yaw_vector[:, 0]) * c.yaw_servo_period / (2 * math.pi)
        return dict(per=per, ctrl=ctrl, x_f=x_f, w_v=w_v, w_c=w_c, nodes=nodes, x_dot=x_dot, target=target,
                    estimate=estimate, latched=latched, force_world=force_world, correction=correction,
                    x=tcp[:, :3], yaw_vector=yaw_vector, yaw_turn=yaw_turn)

    def _latched_target(self, obs: TensorDict, tcp: torch.Tensor) -> torch.Tensor:
        """(B, 3) where a latched arm servoes: the latch point for the hold wait (the jaws closing), then the
        point plus the learned hold offset (the lift) or, with ``goal``, the goal's horizontal position at the
        height ``goal_lift`` gives."""
        point = obs["hold_position"].float()
        waited = (obs["hold_steps"].reshape(-1, 1) >= self.config.hold_wait).float() \
            if "hold_steps" in obs.keys() else 1.0
        if self.goal_lift is None:
            return point + waited * self.hold_offset
        goal = obs["goal_position"].float()
        cues = torch.cat([goal[:, :2] - tcp[:, :2], tcp[:, 2:3] - point[:, 2:3]], -1) * 10.0  # dm
        carry = torch.cat([goal[:, :2], point[:, 2:3] + GOAL_LIFT_RANGE * torch.tanh(self.goal_lift(cues))], -1)
        return point + waited * (carry - point)

    def _vertical_only(self, translation: torch.Tensor) -> torch.Tensor:
        """A translation term (..., 3) that the servo's horizontal motion must not carry: its vertical part
        alone with ``refine_target`` (see the config), all of it otherwise."""
        if self.refine_head is None:
            return translation
        return translation * translation.new_tensor([0.0, 0.0, 1.0])

    def _latch_of(self, obs: TensorDict) -> Optional[torch.Tensor]:
        """(B,) whether the step is latched (``hold_latched`` in the observation: the dataset adds it to
        demonstrations, ``act`` fills it), None without the latch or the key (unlatched)."""
        if not self.config.hold_latch or "hold_latched" not in obs.keys():
            return None
        return obs["hold_latched"].reshape(-1).bool()

    def _act_graph(self, obs: TensorDict, history: torch.Tensor, counts: torch.Tensor) -> dict:
        """What ``act`` computes of one step, given the LSTM window's cached inputs of the earlier steps
        (``history`` (B, memory, .)) and each env's steps since its reset (``counts`` (B,), this one included):
        the step's features, its graph attention (a step's update depends on that step alone, so it is computed
        once), the window with this step's LSTM input gates appended (``history``), the window's output, and
        the action. Only what ``act`` returns leaves it, so a compiled graph hands back few tensors."""
        c = self.config
        step = self._step_features(obs)
        updated, attention = self.temporal.attend(step["nodes"])
        history = torch.cat([history[:, 1:], self.temporal.step_input(updated)[:, None]], 1)
        out = self.temporal.window_output(history, counts)
        action = self._action(self.head(torch.cat([out, step["x_f"]], -1)), step["ctrl"].v_cmd, step["latched"],
                              step["yaw_turn"])
        if c.binary_gripper:  # the demonstrations' command is binary: open +1, close -1
            action = torch.cat([action[:, :6], torch.where(action[:, 6:] < 0, -1.0, 1.0)], -1)
        per, ctrl = step["per"], step["ctrl"]
        return dict(action=action, w_v=step["w_v"], w_c=step["w_c"], sigma_v=per.sigma_v, sigma_c=ctrl.sigma_c,
                    V=ctrl.V, keypoints=per.keypoints_pixel, visual_target=step["estimate"], attention=attention,
                    history=history)

    def compile_inference(self) -> bool:
        """``act``'s per-step graph (:meth:`_act_graph`: perception, control branch, UAAF, node encoders, graph
        attention, the LSTM's window and the head; about 1000 small operators at batch 1) compiled once with
        ``torch.compile``; the latch and anchor bookkeeping stay eager, and so does training. Measured by
        ``python -m bvcf.bench --only policy``: see the README."""
        # the graph reads the LSTM's weights and never calls the module: dynamo's RNN rule would break the graph
        # there (twice) for nothing
        self._compiled_graph = torch._dynamo.config.patch(allow_rnn=True)(torch.compile(self._act_graph,
                                                                                        dynamic=False))
        return True

    def fit_to_data(self, steps: TensorDict) -> None:
        """The normalisation statistics of the demonstrations' observations."""
        self.normalizer.fit(steps["observation"])

    def forward(self, obs: TensorDict, state=None):
        """obs with batch (B, T), a window from a zero LSTM state -> (action (B, T, 7), step features,
        attention, LSTM state)."""
        b, t = obs.batch_size[:2]
        flat = obs.reshape(b * t)
        step = self._step_features(flat)
        out, attention, state = self.temporal(step["nodes"].view(b, t, *step["nodes"].shape[1:]), state)
        raw = self.head(torch.cat([out, step["x_f"].view(b, t, -1)], -1))
        latched = None if step["latched"] is None else step["latched"].view(b, t)
        yaw_turn = None if step["yaw_turn"] is None else step["yaw_turn"].view(b, t)
        return self._action(raw, step["ctrl"].v_cmd.view(b, t, 3), latched, yaw_turn), step, attention, state

    def _action(self, head: torch.Tensor, v_cmd: torch.Tensor, latched: Optional[torch.Tensor],
                yaw_turn: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The control branch's velocity command as the translation step, plus the head's correction;
        rotation and gripper from the head, plus, with the yaw servo, a fraction of the estimated turn
        (the expert's law: FEEDBACK_GAIN of the remaining turn per step, the TCP's z axis pointing down).
        Normalised to the controller's [-1, 1]. While latched the arm's command is the servo's alone (no
        correction, no rotation); with ``refine_target`` its horizontal part always is."""
        c = self.config
        free = torch.ones_like(head[..., :1]) if latched is None else (~latched[..., None]).float()
        translation = v_cmd * c.control_dt / c.pos_scale + free * self._vertical_only(torch.tanh(head[..., :3]))
        rotation = torch.tanh(head[..., 3:6])
        if yaw_turn is not None:
            servo = (-YAW_FEEDBACK_GAIN * yaw_turn / c.rot_scale).clamp(-1, 1)
            rotation = torch.cat([rotation[..., :2], (rotation[..., 2] + servo)[..., None].clamp(-1, 1)], -1)
        return torch.cat([translation.clamp(-1, 1), free * rotation, torch.tanh(head[..., 6:])], -1)

    # the policy interface -------------------------------------------------------
    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Forget the history of the given envs (all if None)."""
        if self._history is None or env_ids is None:
            self._history = None
            return
        self._count[env_ids] = 0
        self._latched[env_ids] = False
        self._latch_point[env_ids] = 0.0
        self._latch_steps[env_ids] = 0
        self._last_gripper[env_ids] = 1.0
        self._anchor_valid[env_ids] = False

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        """One step for a (B,) batch of observations. The LSTM runs from a zero state over the
        last ``memory`` steps of each env (fewer after a reset), as it does over training windows."""
        b = obs.batch_size[0]
        if self._history is None or self._history.shape[0] != b:
            self._history = None
            self._latched = torch.zeros(b, dtype=torch.bool, device=obs.device)
            self._latch_point = torch.zeros(b, 3, device=obs.device)
            self._latch_steps = torch.zeros(b, dtype=torch.long, device=obs.device)
            self._last_gripper = torch.ones(b, device=obs.device)
            self._anchor = torch.zeros(b, 3, device=obs.device)
            self._anchor_valid = torch.zeros(b, dtype=torch.bool, device=obs.device)
        self._latched, self._latch_point, self._latch_steps = step_latch(
            self._latched, self._latch_point, self._latch_steps, self._last_gripper, obs["tcp_pose"][:, :3].float())
        obs = obs.clone(False)
        obs["hold_latched"], obs["hold_position"], obs["hold_steps"] = self._latched, self._latch_point, self._latch_steps
        height = self.config.approach_anchor
        if height > 0:
            tcp_z = obs["tcp_pose"][:, 2].float()
            self._anchor_valid &= ~self._latched
            obs["approach_anchor"] = self._anchor
            obs["approach_anchored"] = self._anchor_valid & (tcp_z - self._anchor[:, 2] < height)
        if self._history is None:
            self._history = torch.zeros(b, self.config.memory, self.temporal.step_input_size, device=obs.device)
            self._count = torch.zeros(b, dtype=torch.long, device=obs.device)
        self._count = (self._count + 1).clamp(max=self.config.memory)
        step = (self._compiled_graph or self._act_graph)(obs, self._history, self._count)
        if height > 0:  # an estimate made from high enough above its target becomes the anchor
            fresh = ~obs["approach_anchored"] & ~self._latched & (tcp_z - step["visual_target"][:, 2] >= height)
            self._anchor = torch.where(fresh[:, None], step["visual_target"], self._anchor)
            self._anchor_valid |= fresh
        self._history = step.pop("history")
        attention = step.pop("attention")
        self._last_gripper = step["action"][:, 6].clone()
        result = TensorDict(dict(step, hold_latched=self._latched.clone()), batch_size=obs.batch_size)
        if attention is not None:
            result["attention"] = attention
        return result

    def loss(self, batch: TensorDict) -> TensorDict:
        """Named loss terms for a (B, T) window batch with ``observation`` and ``action`` entries."""
        c = self.config
        obs, target_action = batch["observation"], batch["action"].float()
        b, t = obs.batch_size[:2]
        action, step, _, _ = self.forward(obs)
        per, ctrl = step["per"], step["ctrl"]
        action_error = weighted_action_error(action, target_action, c.translation_weight)
        demo_velocity = target_action[..., :3].reshape(b * t, 3) * c.pos_scale / c.control_dt
        nll = F.gaussian_nll_loss(ctrl.v_cmd, demo_velocity, ctrl.log_var.exp(), full=False)
        loss_task = action_error + 0.01 * nll
        if "target_position" in batch.keys():
            # eq. 19 on the visual state estimate: x_v's target against the desired state x_d the
            # demonstrations record (in dm, so that a 10 cm miss costs 1)
            target_position = batch["target_position"].reshape(b * t, 3).float()
            refined = self.refine_head is not None and "held_target_position" in batch.keys()
            if refined:
                # the refined estimate is the TCP position across that puts the held body on the target
                held = batch["held_target_position"].reshape(b * t, 3).float()
                target_position = torch.cat([held[:, :2], target_position[:, 2:]], -1)
            miss = (step["estimate"] - target_position) * 10.0
            loss_task = loss_task + (miss**2).sum(-1).mean()
            if refined:
                loss_task = loss_task + c.refine_weight * F.smooth_l1_loss(step["estimate"][:, :2] * 1000.0,
                                                                           target_position[:, :2] * 1000.0, beta=1.0)
        if self.yaw_head is not None and "target_yaw_error" in batch.keys():
            # the turn the recorded states give, as the (cos, sin) the head predicts
            k = 2 * math.pi / c.yaw_servo_period
            turn = batch["target_yaw_error"].reshape(b * t).float() * k
            loss_task = loss_task + F.mse_loss(step["yaw_vector"], torch.stack([turn.cos(), turn.sin()], -1))
        loss_stab = self.stability_hinge(step, action.reshape(b * t, -1)).mean()
        image = self.perception.image_tensor(obs["rgb"].reshape(b * t, *obs["rgb"].shape[2:]),
                                             obs["depth"].reshape(b * t, *obs["depth"].shape[2:]))
        reconstruction = self.decoder(per.feature_maps)
        loss_recon = F.mse_loss(reconstruction, F.adaptive_avg_pool2d(image, reconstruction.shape[-2:]))
        total = loss_task + c.lambda_1 * loss_stab + c.lambda_2 * loss_recon
        return TensorDict(loss=total, loss_task=loss_task, loss_stab=loss_stab, loss_recon=loss_recon,
                          w_v=step["w_v"].mean().detach(), batch_size=[])

    def stability_hinge(self, step: dict, action: torch.Tensor) -> torch.Tensor:
        """Eq. 20 per sample, in discrete form: the surface s of the step with its target detached, and
        s' after one step of the nominal model in which the arm moves at the fused action's velocity v_f,
        s' = lambda (e_f - dt v_f) - v_f; Vdot = (V(s') - V(s)) / dt."""
        c = self.config
        control = self.control
        x_dot = step["x_dot"]
        e_f, s = control.sliding_surface(step["x"], x_dot, step["target"].detach(), step["force_world"],
                                         step["correction"].detach())
        v_f = action[:, :3] * c.pos_scale / c.control_dt
        s_next = control.lam * (e_f - c.control_dt * v_f) - v_f
        v_dot = (lyapunov(s_next) - lyapunov(s)) / c.control_dt
        return lyapunov_hinge(v_dot, s, c.eta, control.boundary)

