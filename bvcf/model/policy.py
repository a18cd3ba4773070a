"""The BVCF policy: perception -> control -> UAAF -> GAT-TF -> action, and its composite loss (eq. 18-23).

Observations are a TensorDict with the keys of :data:`bvcf.envs.OBS_KEYS` (what
:mod:`bvcf.envs` produces; ``goal_position`` too where the task gives a goal),
batched (B,) for ``act`` and (B, T) time windows for ``loss``. The action is
the task controller's normalised ``pd_ee_delta_pose`` command (3 translation,
3 rotation, gripper): the translation is the control branch's velocity
command ``v_cmd`` (servoing to the visual target) over one control step, plus
the head's correction from the fused GAT-TF state; rotation and gripper come
from the head, and where the task scaffold labels the turn a held body needs
(``target_yaw_error``) the rotation about the vertical is a servo on its
visual estimate plus the head's correction. The policy knows no task: what a
task tells every method alike (the hold, the goal carry, privileged training
labels, the held body's symmetry) is the task scaffold's
(:mod:`bvcf.scaffold`), which wraps this policy as it wraps every baseline.
Proprioceptive and F/T inputs of the encoders are normalised with the
demonstrations' statistics (``fit_to_data``).

Loss (eq. 18): L = L_task + lambda_1 L_stab + lambda_2 L_recon, where
- L_task (eq. 19) compares what the fused state decodes to with the
  demonstrated motion x_d: the squared error of the action, plus the
  Gaussian negative log-likelihood of the demonstrated TCP velocity under the
  control branch's command v_cmd and its covariance Sigma_c (which is how
  Sigma_c of eq. 12 is learned), plus, where the scaffold gives the task's
  target as a training label (``target_position``), the squared error of the
  visual target estimate x_v that the control branch servoes to;
- L_stab (eq. 20) = max(0, Vdot + eta ||s||) (eta only outside the boundary
  layer), with Vdot the discrete change of V over one step of the nominal
  model when the arm executes the fused action (see :mod:`.control`). The
  target is detached inside L_stab: the hinge constrains the action, and
  cannot be met by moving the target the surface is built on;
- L_recon (eq. 21) = ||I_t - I_hat_t||^2 of a decoder from the visual
  feature maps to the RGB-D image at 1/4 resolution.
The visual target x_d that the control branch servoes to comes from the
keypoints, so L_task and L_stab reach theta_v through the control path
(eq. 22) unless ``e2e=False``: then every visual output is detached where it
meets the control branch, the fusion or the head, and perception learns from
its own losses alone (L_recon, and the target estimate's error where the label
exists).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Optional

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from bvcf.agents.ur5e.kinematics import position_jacobian

from bvcf.data.normalization import ObservationNormalizer
from bvcf.envs import ACTION_DIM, COMMAND_HISTORY, GOAL_SIZE, policy_inputs, state_size
from bvcf.layers import YawLabelHead, masked_mean, weighted_action_error
from bvcf.policy_interface import Policy, register_policy

from .control import (SlidingModeImpedance, contact_force, lyapunov, lyapunov_hinge, max_servo_gain,
                      visual_error_correction, wrench_to_world)
from .fusion import FUSION_MODES, UAAF
from .gat_tf import GATTemporalFusion
from .perception import WHITE_BALANCE, VisualPerception, check_keypoint_cell, levelled_extrinsic, normalize_pixels


RELATIVE_ARM_SIZE = 3 + 4 + 2
"""the relative arm state: TCP position from the target estimate, TCP orientation, the gripper's joints"""
ESTIMATE_CORRECTION_UNIT = 0.01
"""m per unit of the estimate correction head's output"""
ESTIMATE_HUBER_WEIGHT = 0.01
"""weight of the target estimate's Huber term in mm (1 mm beta) beside eq. 19's squared miss in dm: a 7 mm miss
costs 0.065 and pulls 7 times harder than the squared term, a 1 mm miss 50 times"""


def heading_to_world(offset: torch.Tensor, quaternion: torch.Tensor) -> torch.Tensor:
    """(B, 3) offsets in the heading frame of ``quaternion`` (w, x, y, z; its x axis' yaw about the vertical; z
    stays z) -> world."""
    w, x, y, z = quaternion.unbind(-1)
    angle = torch.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))  # the rotated x axis' heading
    cos, sin = angle.cos(), angle.sin()
    return torch.stack([cos * offset[:, 0] - sin * offset[:, 1], sin * offset[:, 0] + cos * offset[:, 1],
                        offset[:, 2]], -1)


JAM_WIGGLE_STEPS = 8
"""control steps of one cycle of ``BVCFConfig.jam_wiggle`` (0.4 s at 20 Hz)"""


@dataclass
class BVCFConfig:
    """BVCF's configuration (paper section 3).

    Model:
        num_keypoints: spatial-softmax keypoints of the perception CNN (eq. 5).
        channels: feature-map channels of the perception CNN.
        keypoint_cell: image pixels per side of a cell of the keypoints' grid, 4 or 2 (a 16 x 16 or 32 x 32
            grid at 64 px): the finest step in which a keypoint's pixel is back-projected.
        feature_dim: width of every node of the graph (eq. 15).
        heads, head_dim: graph-attention heads and the width of each (eq. 15-16).
        hidden: LSTM width (eq. 17).
        memory: steps the LSTM sees in ``act``, from a zero state, as in the training windows.
        fusion: ``uncertainty`` is UAAF (eq. 13-14); ``equal`` fixes w_v = w_c = 1/2 (the no-UAAF ablation);
            ``learned`` is one learned, input-independent w_v (the static attention fusion baseline).
        graph_attention: multi-head graph attention over the nodes (eq. 15-16); off, the nodes concatenated.
        temporal_memory: the LSTM over time (eq. 17); off, an MLP of the current step alone.
        e2e: control losses reach the visual parameters (eq. 22); off, perception learns from its own losses.
        target_filter: the servo's target is UAAF's fusion of the visual estimate z_k with its prediction, the last
            fused estimate (eq. 13-14 applied to the target: x_k = w_v z_k + w_c x_{k-1}, the target of a static
            body held in the world frame, so a picture UAAF distrusts leaves the target where it was); off (the
            default: on, the policy stalled above the object on grasp, docs/experiments.md), the servo aims at z_k
            alone.
        calibrated_uncertainty: Sigma_v of eq. 7 is a learned diagonal covariance of the target estimate z (dm^2),
            fitted by its Gaussian negative log-likelihood against the scaffold's ``target_position`` label; off,
            the keypoints' spatial spread, which nothing ties to the estimate's error.
        estimate_refinement: the visual target estimate z is the keypoints' weighted mean plus a correction that a
            head regresses, in the TCP's heading frame, from where the keypoints lie in the image (pixels, depth)
            and perception's features; and eq. 19's term on z adds a Huber term in millimetres. The weighted mean
            of points on surfaces cannot name a point in the air (the TCP position that puts a held body on its
            target), and a squared miss in dm hardly pulls at the last millimetres (docs/experiments.md).
        relative_estimate: z is the TCP's position plus the difference of two weighted means of the keypoints
            (the target's and an anchor's, one that moves with the TCP such as a held body or the fingers) and a
            learned offset in the TCP's heading frame: the camera's calibration error moves every back-projected
            point alike, so it cancels out of the difference, where the absolute mean moves with it (a
            millimetre of clearance against a few of calibration error).
        horizontal_servo: the horizontal motion is the control branch's servo to the target estimate alone: no
            learned lateral offset (``lateral_offset`` unused), no head correction across and eq. 11's visual term
            only vertical, so that a precise estimate is a precise motion (each of those terms moves the arm
            across by millimetres a step where a task's clearance is one).
        aligned_descent: m, 0 off: in closed loop (``act``) the downward part of the translation step is scaled
            by exp(-(e / a)^2), e the servo's own remaining horizontal error to its target, so that the arm
            descends onto a target once it is above it, as a servo that lines up and then approaches does;
            behaviour cloning learns the demonstrations' descent pace, which goes on whether or not the motion
            across has closed. Not in the training loss, which fits the demonstrator's commands as they were
            (gated there, the loss pulled the descent down where the expert descends while still across).
        contact_guard: N, 0 off: in closed loop (``act``) the downward part of the translation step is scaled
            by exp(-(f / g)^2), f the wrist's contact force beyond the control branch's deadband, so that a held
            body pressed onto a rim is not driven on down through the fingers while the servo across goes on
            (a force-guarded move); the step down resumes as the force falls. Not in the training loss: the
            demonstrations never press on anything.
        jam_wiggle: degrees, 0 off (needs ``contact_guard``): while the guard holds the descent, the arm turns to
            and fro about the vertical by about this much either side, one cycle every :data:`JAM_WIGGLE_STEPS`
            control steps, so that a square peg pressed onto the rim a degree or two off the hole's turn passes
            through the turn where it fits (a wiggle, the classical search for a jammed peg).
        level_camera: the wrist camera's reported rotation is levelled by the horizontal surfaces its depth sees
            (:func:`bvcf.model.perception.levelled_extrinsic`) before anything is back-projected: a calibration
            error that tilts the camera turns every seen offset between two points, which no difference of
            points cancels (a vertical offset of 5 cm turned by 3 degrees moves 2.6 mm across); the tilt is
            observable from the table, the turn about the vertical is not and stays as reported.
        goal: the task gives ``goal_position`` (m, world), an input of the joint node relative to the TCP.
        yaw_period: rad, the period of the task scaffold's ``target_yaw_error`` label (set by bvcf.train where
            the scaffold offers it; 0: none). With it, perception's features give a visual estimate of the turn
            the held body needs (:class:`bvcf.layers.YawLabelHead`, learned against the label in L_task), and
            the rotation about the vertical is a servo on that estimate plus the head's correction, as the
            translation is a servo on the target estimate plus the head's.
    Loss:
        lambda_1: weight of L_stab (eq. 18).
        lambda_2: weight of L_recon (eq. 18).
        eta: Lyapunov decrease rate of eq. 4 / 20, 1/s.
        translation_weight: weight of the translation dimensions in L_task's action error (a 1 cm step error,
            0.1, then costs about what a 0.3 error of the gripper command does).
    Control:
        beta: UAAF temperature (eq. 13).
        control_dt: s per control step.
        pos_scale: m per unit of the normalised translation action.
        rot_scale: rad per unit of the normalised rotation action.
        impedance_yield: m, the most a contact force (beyond 5 N) may move the impedance target (eq. 8); 0 off.
        lateral_offset: m, the most the learned target offset moves x_d across (x, y) from the visual target.
        joint_dropout: the probability that a training step's joint node (arm state: joint positions and
            velocities, TCP pose) is zeroed, so that when to close is learned from the picture and the control
            branch's relative error rather than from the TCP's absolute height alone (0 off; never at inference;
            0.5 by default, docs/experiments.md).
        relative_arm: the joint node and the servo target's offset read the TCP's position relative to the visual
            target estimate (dm) with its orientation and the gripper's joints, in place of the absolute arm
            state (every joint position, the TCP's world position), so that no absolute height tells the
            policy when to close (on by default; docs/experiments.md: the runs closed at a height, not at the
            object).
        delay_steps: the action delay (control steps) the servo gain is designed for: its dominant poles stay real
            up to this delay (:func:`.control.max_servo_gain`); 2 is the tasks' ``strong`` level, 1 by default
            (designed for 2, the bound slows the descent at every level: docs/experiments.md).
        inflight_commands: the control node reads the commands executed at the last
            :data:`bvcf.envs.COMMAND_HISTORY` steps (``previous_actions``), as the expert's Smith predictor does:
            with them and the arm's velocity the policy could tell how much of its motion is still in flight, so
            that demonstrations at several actuation delays do not average into one slow descent. Off by default:
            on, the policy copied its last command (the copycat problem of behaviour cloning with an action
            history) and stalled above the object (docs/experiments.md).
        white_balance: the wrist RGB goes in white-balanced (:func:`.perception.gray_world`), so that a coloured
            light, one gain per channel, does not change what perception sees.
    """

    # model
    num_keypoints: int = 16
    channels: int = 32
    keypoint_cell: int = 4
    feature_dim: int = 64
    heads: int = 4
    head_dim: int = 16
    hidden: int = 128
    memory: int = 8
    fusion: str = "uncertainty"
    graph_attention: bool = True
    temporal_memory: bool = True
    e2e: bool = True
    target_filter: bool = False
    calibrated_uncertainty: bool = True
    estimate_refinement: bool = False
    relative_estimate: bool = False
    horizontal_servo: bool = False
    aligned_descent: float = 0.0
    contact_guard: float = 0.0
    jam_wiggle: float = 0.0
    level_camera: bool = False
    goal: bool = False
    yaw_period: float = 0.0
    # loss
    lambda_1: float = 0.1
    lambda_2: float = 0.1
    eta: float = 0.05
    translation_weight: float = 10.0
    # control
    beta: float = 1.0
    control_dt: float = 0.05
    pos_scale: float = 0.1
    rot_scale: float = 0.1
    impedance_yield: float = 0.0
    lateral_offset: float = 0.2
    delay_steps: int = 1
    joint_dropout: float = 0.5
    relative_arm: bool = True
    inflight_commands: bool = False
    white_balance: bool = WHITE_BALANCE

    added_fields: ClassVar[dict] = dict(target_filter=False, calibrated_uncertainty=False, delay_steps=1,
                                        joint_dropout=0.0, relative_arm=False, inflight_commands=False,
                                        white_balance=False, keypoint_cell=4,
                                        estimate_refinement=False, horizontal_servo=False, aligned_descent=0.0,
                                        relative_estimate=False, level_camera=False, contact_guard=0.0,
                                        jam_wiggle=0.0)
    """fields added after checkpoints were written, with the value those checkpoints were trained with"""
    closed_loop_fields: ClassVar[tuple[str, ...]] = ("aligned_descent", "contact_guard", "jam_wiggle", "level_camera")
    """fields that hold no parameter and change only how trained weights act, which ``python -m bvcf.variant``
    may change on a trained checkpoint"""

    def __post_init__(self):
        if self.fusion not in FUSION_MODES:
            raise ValueError(f"BVCFConfig.fusion: unknown mode {self.fusion!r}; valid: {', '.join(FUSION_MODES)}")
        for name in ("num_keypoints", "channels", "feature_dim", "heads", "head_dim", "hidden", "memory"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"BVCFConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.jam_wiggle > 0 and not self.contact_guard > 0:
            raise ValueError("BVCFConfig.jam_wiggle acts while the contact guard holds the descent: give contact_guard")
        if not 0 <= self.joint_dropout < 1:
            raise ValueError(f"BVCFConfig.joint_dropout must be in [0, 1), got {self.joint_dropout!r}")
        for name in ("lambda_1", "lambda_2", "eta", "translation_weight", "beta", "impedance_yield",
                     "lateral_offset", "aligned_descent", "contact_guard", "jam_wiggle"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"BVCFConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        check_keypoint_cell(self.keypoint_cell, "BVCFConfig.keypoint_cell")
        if not (isinstance(self.delay_steps, int) and 0 <= self.delay_steps <= 10):
            raise ValueError(f"BVCFConfig.delay_steps must be an integer in [0, 10], got {self.delay_steps!r}")
        if not 0 <= self.yaw_period <= 2 * math.pi:
            raise ValueError(f"BVCFConfig.yaw_period must be in [0, 2 pi] rad, got {self.yaw_period!r}")
        for name in ("control_dt", "pos_scale", "rot_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BVCFConfig.{name} must be > 0, got {getattr(self, name)!r}")


@dataclass
class StaticAttentionConfig(BVCFConfig):
    """The static attention fusion baseline: BVCF's encoders and control branch, one learned fusion weight
    for every input (no uncertainty weighting), no temporal graph (a concatenation MLP, no LSTM)."""

    fusion: str = "learned"
    graph_attention: bool = False
    temporal_memory: bool = False


@register_policy("static_attention", StaticAttentionConfig)
@register_policy("bvcf", BVCFConfig)
class BVCFPolicy(Policy):
    masks_action_labels = True
    reads_extrinsics = True

    def __init__(self, config: Optional[BVCFConfig] = None):
        super().__init__()
        self.config = c = config or BVCFConfig()
        self.required_keys = policy_inputs(c.goal)
        self.perception = VisualPerception(c.num_keypoints, c.channels, c.feature_dim, c.white_balance,
                                           c.keypoint_cell)
        self.target_weights = nn.Linear(c.feature_dim, c.num_keypoints)
        self.estimate_correction = nn.Sequential(
            nn.Linear(c.feature_dim + 3 * c.num_keypoints, c.feature_dim), nn.ReLU(), nn.Linear(c.feature_dim, 3)
        ) if c.estimate_refinement else None
        if c.relative_estimate:  # which keypoints move with the TCP, and the target's offset from them (heading frame)
            self.anchor_weights = nn.Linear(c.feature_dim, c.num_keypoints)
            self.anchor_offset = nn.Parameter(torch.zeros(3))
        if c.calibrated_uncertainty:  # log diag(Sigma_v) of the target estimate, dm^2, from what perception saw
            self.estimate_log_var = nn.Sequential(nn.Linear(c.feature_dim + 2, c.feature_dim), nn.ReLU(),
                                                  nn.Linear(c.feature_dim, 3))
        # where to go relative to the target depends on the phase, which the arm and gripper state tell
        arm_size = RELATIVE_ARM_SIZE if c.relative_arm else state_size(("qpos", "tcp_pose"))
        self.target_offset = nn.Sequential(nn.Linear(c.feature_dim + arm_size, c.feature_dim), nn.ReLU(),
                                           nn.Linear(c.feature_dim, 3))
        self.desired_features = nn.Parameter(torch.zeros(c.num_keypoints, 2))  # s_v* of eq. 11
        self.control = SlidingModeImpedance(dt=c.control_dt, feature_dim=c.feature_dim, max_yield=c.impedance_yield,
                                            delay_steps=c.delay_steps)
        self.yaw_head = YawLabelHead(c.feature_dim, c.yaw_period) if c.yaw_period > 0 else None
        if self.yaw_head is not None:  # the yaw servo's gain, below the delay's bound as the translation servo's
            self.raw_yaw_servo = nn.Parameter(torch.logit(torch.tensor(0.88)))
        control_dim = 3 + 3 + 3 + 1 + (COMMAND_HISTORY * ACTION_DIM if c.inflight_commands else 0)  # u, s, e_f, V
        self.uaaf = UAAF(c.feature_dim, control_dim, c.feature_dim, c.beta, mode=c.fusion)
        joint_inputs = arm_size + state_size(("qvel",)) + (GOAL_SIZE if c.goal else 0)
        self.joint_encoder = nn.Sequential(nn.Linear(joint_inputs, c.feature_dim), nn.ReLU(), nn.Linear(c.feature_dim, c.feature_dim))
        self.force_encoder = nn.Sequential(nn.Linear(state_size(("ft_wrench",)), c.feature_dim), nn.ReLU(), nn.Linear(c.feature_dim, c.feature_dim))
        self.temporal = GATTemporalFusion(c.feature_dim, 4, c.heads, c.head_dim, c.hidden, graph=c.graph_attention,
                                          memory=c.temporal_memory)
        self.head = nn.Sequential(nn.Linear(c.hidden + c.feature_dim, c.hidden), nn.ReLU(), nn.Linear(c.hidden, ACTION_DIM))
        self.decoder = nn.Sequential(nn.Conv2d(c.channels, c.channels, 3, padding=1), nn.ReLU(), nn.Conv2d(c.channels, 4, 1))
        self.normalizer = ObservationNormalizer()
        self._history: Optional[torch.Tensor] = None  # (B, memory, .): the last steps' inputs of the LSTM
        self._steps: Optional[torch.Tensor] = None  # (B,) steps since the env's reset
        self._prior: Optional[torch.Tensor] = None  # (B, 3) m, world: the last fused target estimate
        self._commands: Optional[torch.Tensor] = None  # (B, COMMAND_HISTORY * 7), with inflight_commands: the last
        # steps' executed commands
        self._compiled_graph = None  # act's per-step graph, once compile_inference has compiled it

    # one time step, flattened over (B*T) ---------------------------------------
    def _to_control(self, t: torch.Tensor) -> torch.Tensor:
        # without e2e a visual output is detached where it meets control, fusion or head; perception's own
        # losses (reconstruction, the target estimate's error) still reach it
        return t if self.config.e2e else t.detach()

    def _perceive(self, obs: TensorDict) -> dict:
        """What one step's observation gives before fusion, for a flat (N,) batch: perception, the visual target
        estimate z (m, world) and its uncertainty sigma_v (eq. 7), the servo target's learned offset from it,
        and the arm's state the control branch reads."""
        c = self.config
        extrinsic = obs["extrinsic"]
        if c.level_camera:
            extrinsic = levelled_extrinsic(obs["depth"], obs["intrinsic"], extrinsic)
        per = self.perception(obs["rgb"], obs["depth"], obs["intrinsic"], extrinsic)
        weights = torch.softmax(self.target_weights(per.features), -1)
        estimate = (weights[..., None] * per.keypoints_world).sum(1)  # z: where vision puts the target
        tcp = obs["tcp_pose"].float()
        if c.relative_estimate:
            anchor = torch.softmax(self.anchor_weights(per.features), -1)
            seen_offset = estimate - (anchor[..., None] * per.keypoints_world).sum(1)
            estimate = tcp[:, :3] + seen_offset + heading_to_world(
                self.anchor_offset.expand(len(tcp), 3) * ESTIMATE_CORRECTION_UNIT, tcp[:, 3:7])
        if self.estimate_correction is not None:
            size = float(max(obs["rgb"].shape[-3:-1]))
            cues = torch.cat([per.features, per.keypoints_pixel.flatten(1) / size, per.keypoint_depth], -1)
            estimate = estimate + heading_to_world(self.estimate_correction(cues) * ESTIMATE_CORRECTION_UNIT,
                                                   tcp[:, 3:7])
        estimate_log_var, sigma_v = None, per.sigma_v
        if c.calibrated_uncertainty:
            # read from what perception saw, fitted by the likelihood alone (the inputs and the covariance term
            # of sigma_v are detached): calibration must not reshape perception, nor the fusion re-fit it
            seen = torch.cat([per.features, per.entropy[:, None], per.covariance_trace[:, None]], -1).detach()
            estimate_log_var = self.estimate_log_var(seen).clamp(-12, 6)
            sigma_v = per.entropy + estimate_log_var.exp().sum(-1).detach()
        features = self._to_control(per.features)
        qpos, qvel = obs["qpos"].float(), obs["qvel"].float()
        arm = self._arm_state(obs, estimate)
        lateral = 0.0 if c.horizontal_servo else c.lateral_offset
        reach = tcp.new_tensor([lateral, lateral, 0.2])
        offset = reach * torch.tanh(self.target_offset(torch.cat([features, arm], -1)))  # up to 20 cm above
        x_dot = (position_jacobian(qpos[:, :6]).float() @ qvel[:, :6, None])[..., 0]
        force_world = wrench_to_world(obs["ft_wrench"].float()[:, :3], tcp[:, 3:7])
        rotation_wc = extrinsic[:, :, :3].float().transpose(1, 2)
        normalized = normalize_pixels(self._to_control(per.keypoints_pixel), obs["intrinsic"].float())
        correction = visual_error_correction(normalized, torch.tanh(self.desired_features).expand_as(normalized),
                                             self._to_control(per.keypoint_depth), rotation_wc)
        # the correction is a small servo term: bound it to the scale of the workspace
        correction = 0.05 * torch.tanh(correction / 0.05)
        correction = self._across_from_servo(correction)
        yaw_vector = yaw_turn = None
        if self.yaw_head is not None:
            yaw_vector = self.yaw_head.vector(per.features)
            yaw_turn = self._to_control(self.yaw_head.turn(yaw_vector))
        return dict(per=per, estimate=estimate, estimate_log_var=estimate_log_var, arm=arm,
                    sigma_v=self._to_control(sigma_v), features=features, offset=offset, x=tcp[:, :3],
                    x_dot=x_dot, force_world=force_world, correction=correction, yaw_vector=yaw_vector,
                    yaw_turn=yaw_turn)

    def _arm_state(self, obs: TensorDict, estimate: torch.Tensor) -> torch.Tensor:
        """The arm's state the joint node and the target offset read: normalised joint positions and TCP pose,
        or with ``relative_arm`` the TCP's position from the visual estimate (dm), its orientation and the
        gripper's two joints."""
        if not self.config.relative_arm:
            return self.normalizer.cat(obs, ("qpos", "tcp_pose"))
        tcp = obs["tcp_pose"].float()
        relative = (tcp[:, :3] - self._to_control(estimate)) * 10.0
        return torch.cat([relative, tcp[:, 3:7], self.normalizer("qpos", obs["qpos"])[:, 6:8]], -1)

    def _weigh(self, seen: dict) -> tuple[torch.Tensor, object]:
        """(w_v (N,), the control branch servoing on the visual estimate) of one step: eq. 13 with sigma_c
        (eq. 12) of that branch. The weight does not depend on the prior, so a window's fused estimates are a
        linear recursion (:meth:`_fused`)."""
        z = self._to_control(seen["estimate"])
        at_estimate = self.control(seen["x"], seen["x_dot"], z + seen["offset"], seen["force_world"],
                                   seen["correction"])
        w_v, _ = self.uaaf.weights(seen["sigma_v"], at_estimate.sigma_c)
        return w_v, at_estimate

    def _fused(self, z: torch.Tensor, w_v: torch.Tensor, prior: Optional[torch.Tensor]) -> torch.Tensor:
        """The fused target estimates (B, T, 3) of a window of estimates z (B, T, 3) and weights w_v (B, T):
        x_k = w_v z_k + w_c x_{k-1} from ``prior`` (B, 3) before the first step (None: the window starts an
        episode, x_0 = z_0); z itself without ``target_filter``."""
        if not self.config.target_filter:
            return z
        fused, last = [], z[:, 0] if prior is None else prior
        for k in range(z.shape[1]):
            last = w_v[:, k, None] * z[:, k] + (1.0 - w_v[:, k, None]) * last
            fused.append(last)
        return torch.stack(fused, 1)

    def _step_features(self, obs: TensorDict, prior: Optional[torch.Tensor] = None, seen: Optional[dict] = None,
                       window: Optional[tuple[int, int]] = None) -> dict:
        """The step features of a flat (N,) batch: one step of N envs given each row's prior (N, 3) (None: the
        step is the first, the visual estimate stands in), or, with ``window`` = (B, T), N = B*T steps of B
        windows, each from its first step."""
        seen = self._perceive(obs) if seen is None else seen
        w_v, at_estimate = self._weigh(seen)
        b, t = window or (len(w_v), 1)
        fused = self._fused(self._to_control(seen["estimate"]).reshape(b, t, 3), w_v.reshape(b, t),
                            None if window else prior).reshape(b * t, 3)
        target = fused + seen["offset"]  # x_d the control branch servoes to
        ctrl = self.control(seen["x"], seen["x_dot"], target, seen["force_world"], seen["correction"]) \
            if self.config.target_filter else at_estimate
        control_state = [ctrl.u, ctrl.s, ctrl.e_f, ctrl.V[:, None]]
        if self.config.inflight_commands:
            if "previous_actions" not in obs.keys():
                raise KeyError("BVCFConfig.inflight_commands reads the observation key previous_actions "
                               "(bvcf.data.dataset.previous_actions fills it into demonstrations)")
            control_state.append(obs["previous_actions"].float())
        control_state = torch.cat(control_state, -1)
        x_f, x_v, x_c = self.uaaf.fuse(seen["features"], control_state, w_v)
        w_c = 1.0 - w_v
        proprio = torch.cat([seen["arm"], self.normalizer("qvel", obs["qvel"])], -1) if self.config.relative_arm \
            else self.normalizer.cat(obs, ("qpos", "qvel", "tcp_pose"))
        if self.config.goal:  # in dm from the TCP
            proprio = torch.cat([proprio, (obs["goal_position"].float() - seen["x"]) * 10.0], -1)
        joint = self.joint_encoder(proprio)
        if self.training and self.config.joint_dropout > 0 and torch.is_grad_enabled():  # never in act
            keep = torch.rand(joint.shape[0], 1, device=joint.device) >= self.config.joint_dropout
            joint = joint * keep / (1.0 - self.config.joint_dropout)
        wrench = self.force_encoder(self.normalizer("ft_wrench", obs["ft_wrench"].float()))
        nodes = torch.stack([2 * w_v[:, None] * x_v, joint, wrench, 2 * w_c[:, None] * x_c], 1)
        return dict(per=seen["per"], ctrl=ctrl, x_f=x_f, w_v=w_v, w_c=w_c, nodes=nodes, x_dot=seen["x_dot"],
                    target=target, estimate=seen["estimate"], estimate_log_var=seen["estimate_log_var"],
                    fused_estimate=fused, force_world=seen["force_world"], correction=seen["correction"],
                    x=seen["x"], yaw_vector=seen["yaw_vector"], yaw_turn=seen["yaw_turn"])

    def _act_graph(self, obs: TensorDict, history: torch.Tensor, steps: torch.Tensor, prior: torch.Tensor,
                   first: torch.Tensor) -> dict:
        """What ``act`` computes of one step, given the LSTM window's cached inputs of the earlier steps
        (``history`` (B, memory, .)), each env's steps since its reset (``steps`` (B,), this one included; the
        window holds the last ``memory`` of them), the
        last fused target estimate (``prior`` (B, 3)) and whether this is an env's first step since its reset
        (``first`` (B,), where the prior is not used): the step's features, its graph attention (a step's update
        depends on that step alone, so it is computed once), the window with this step's LSTM input gates
        appended (``history``), the window's output, and the action. Only what ``act`` returns leaves it, so a
        compiled graph hands back few tensors."""
        seen = self._perceive(obs)
        prior = torch.where(first[:, None], self._to_control(seen["estimate"]), prior)
        step = self._step_features(obs, prior, seen)
        updated, attention = self.temporal.attend(step["nodes"])
        history = torch.cat([history[:, 1:], self.temporal.step_input(updated)[:, None]], 1)
        out = self.temporal.window_output(history, steps.clamp(max=self.config.memory))
        action = self._action(self.head(torch.cat([out, step["x_f"]], -1)), step["ctrl"].v_cmd, step["yaw_turn"])
        action = self._gated_descent(action, step["target"], step["x"], step["force_world"], steps)
        per, ctrl = step["per"], step["ctrl"]
        out = dict(action=action, w_v=step["w_v"], w_c=step["w_c"], sigma_v=seen["sigma_v"], sigma_c=ctrl.sigma_c,
                   V=ctrl.V, keypoints=per.keypoints_pixel, visual_target=step["estimate"],
                   fused_target=step["fused_estimate"], attention=attention, history=history)
        if step["yaw_turn"] is not None:  # rad the yaw head says the held body must still turn, what it servoes
            out["yaw_turn"] = step["yaw_turn"]
        return out

    def compile_inference(self) -> bool:
        """``act``'s per-step graph (:meth:`_act_graph`: perception, control branch, UAAF, node encoders, graph
        attention, the LSTM's window and the head) compiled once with ``torch.compile``; training stays eager.
        ``python -m bvcf.bench --only policy`` measures what it gains."""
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
        step = self._step_features(flat, window=(b, t))
        out, attention, state = self.temporal(step["nodes"].view(b, t, *step["nodes"].shape[1:]), state)
        raw = self.head(torch.cat([out, step["x_f"].view(b, t, -1)], -1))
        yaw_turn = None if step["yaw_turn"] is None else step["yaw_turn"].view(b, t)
        return self._action(raw, step["ctrl"].v_cmd.view(b, t, 3), yaw_turn), step, attention, state

    @property
    def yaw_gain(self) -> torch.Tensor:
        """The yaw servo's per-step gain: the fraction of the estimated turn commanded per control step, below
        :func:`.control.max_servo_gain` of ``delay_steps`` (the rotation about the vertical is the same delayed
        integrator as each translation axis)."""
        return max_servo_gain(self.config.delay_steps) * torch.sigmoid(self.raw_yaw_servo)

    def _across_from_servo(self, translation: torch.Tensor) -> torch.Tensor:
        """A translation term (..., 3) beside the servo's: its vertical part alone with ``horizontal_servo`` (the
        motion across is the servo's), all of it otherwise."""
        if not self.config.horizontal_servo:
            return translation
        return torch.cat([torch.zeros_like(translation[..., :2]), translation[..., 2:]], -1)

    def _action(self, head: torch.Tensor, v_cmd: torch.Tensor, yaw_turn: Optional[torch.Tensor] = None
                ) -> torch.Tensor:
        """The control branch's velocity command as the translation step, plus the head's correction (its
        vertical part alone with ``horizontal_servo``); rotation and gripper from the head, and with the yaw servo
        (``yaw_turn``, rad) its step added to the rotation about the vertical (the TCP's z axis points down, so a
        positive turn is a negative command). Normalised to the controller's [-1, 1]."""
        c = self.config
        translation = v_cmd * c.control_dt / c.pos_scale + self._across_from_servo(torch.tanh(head[..., :3]))
        rotation = torch.tanh(head[..., 3:6])
        if yaw_turn is not None:
            servo = -self.yaw_gain * yaw_turn / c.rot_scale
            rotation = torch.cat([rotation[..., :2], rotation[..., 2:] + servo[..., None]], -1)
        return torch.cat([translation.clamp(-1, 1), rotation.clamp(-1, 1), torch.tanh(head[..., 6:])], -1)

    def _gated_descent(self, action: torch.Tensor, target: torch.Tensor, x: torch.Tensor,
                       force_world: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """The closed loop's action (B, 7): a step down scaled by exp(-(e / aligned_descent)^2), e the servo's
        remaining error across, from the TCP ``x`` (B, 3) to its ``target`` (B, 3), m, and by
        exp(-(f / contact_guard)^2), f the contact force beyond the deadband in ``force_world`` (B, 3), N; each
        factor 1 where its option is 0. With ``jam_wiggle``, a turn about the vertical added in proportion to
        how far the guard holds the descent, in phase with each env's steps since its reset ``steps`` (B,)."""
        c = self.config
        if c.aligned_descent <= 0 and c.contact_guard <= 0:
            return action
        gate = torch.ones_like(action[:, 2])
        if c.aligned_descent > 0:
            across_error = torch.linalg.norm((target - x)[:, :2], dim=-1)
            gate = gate * torch.exp(-(across_error / c.aligned_descent) ** 2)
        held = torch.zeros_like(gate)  # how far the contact guard holds the step down, in [0, 1]
        if c.contact_guard > 0:
            pressed = torch.linalg.norm(contact_force(force_world, self.control.force_deadband), dim=-1)
            held = 1 - torch.exp(-(pressed / c.contact_guard) ** 2)
            gate = gate * (1 - held)
        vertical = action[:, 2:3]
        action = torch.cat([action[:, :2], vertical - (1 - gate[:, None]) * vertical.clamp(max=0), action[:, 3:]], -1)
        if c.jam_wiggle > 0:
            # a turn of a cos(2 pi k / N) a step adds up to a N / (2 pi) sin(2 pi k / N): jam_wiggle either side
            rate = math.radians(c.jam_wiggle) * 2 * math.pi / JAM_WIGGLE_STEPS / c.rot_scale
            wiggle = held * rate * torch.cos(2 * math.pi * steps.to(action.dtype) / JAM_WIGGLE_STEPS)
            action = torch.cat([action[:, :5], (action[:, 5] + wiggle).clamp(-1, 1)[:, None], action[:, 6:]], -1)
        return action

    # the policy interface -------------------------------------------------------
    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Forget the history of the given envs (all if None)."""
        if self._history is None or env_ids is None:
            self._history = None
            return
        self._steps[env_ids] = 0

    @torch.no_grad()
    def act(self, obs: TensorDict) -> TensorDict:
        """One step for a (B,) batch of observations. The LSTM runs from a zero state over the
        last ``memory`` steps of each env (fewer after a reset), as it does over training windows."""
        b = obs.batch_size[0]
        if self._history is None or self._history.shape[0] != b:
            self._history = torch.zeros(b, self.config.memory, self.temporal.step_input_size, device=obs.device)
            self._steps = torch.zeros(b, dtype=torch.long, device=obs.device)
            self._prior = torch.zeros(b, 3, device=obs.device)
            self._commands = torch.zeros(b, COMMAND_HISTORY * ACTION_DIM, device=obs.device) \
                if self.config.inflight_commands else None
        first = self._steps == 0
        if self._commands is not None:  # an env's commands from before its reset are not in flight
            self._commands = torch.where(first[:, None], torch.zeros_like(self._commands), self._commands)
            obs = obs.clone(False)
            obs["previous_actions"] = self._commands
        self._steps = self._steps + 1
        step = (self._compiled_graph or self._act_graph)(obs, self._history, self._steps, self._prior, first)
        self._history = step.pop("history")
        self._prior = step["fused_target"]
        if self._commands is not None:
            self._commands = torch.cat([step["action"], self._commands[:, :-ACTION_DIM]], -1)
        attention = step.pop("attention")
        result = TensorDict(step, batch_size=obs.batch_size)
        if attention is not None:
            result["attention"] = attention
        return result

    def executed(self, action: torch.Tensor) -> None:
        """The last command as the envs received it (the scaffold's hold replaces the translation)."""
        if self._commands is not None:
            self._commands[:, :ACTION_DIM] = action.to(self._commands.dtype)

    def loss(self, batch: TensorDict) -> TensorDict:
        """Named loss terms for a (B, T) window batch with ``observation`` and ``action`` entries."""
        c = self.config
        obs, target_action = batch["observation"], batch["action"].float()
        b, t = obs.batch_size[:2]
        action, step, _, _ = self.forward(obs)
        per, ctrl = step["per"], step["ctrl"]
        labelled = batch.get("action_labelled", None)  # the steps whose command is a label (all by default)
        action_error = weighted_action_error(action, target_action, c.translation_weight, labelled)
        demo_velocity = target_action[..., :3].reshape(b * t, 3) * c.pos_scale / c.control_dt
        if labelled is None:
            nll = F.gaussian_nll_loss(ctrl.v_cmd, demo_velocity, ctrl.log_var.exp(), full=False)
        else:
            nll = masked_mean(F.gaussian_nll_loss(ctrl.v_cmd, demo_velocity, ctrl.log_var.exp(), full=False,
                                                  reduction="none").mean(-1), labelled.reshape(b * t))
        loss_task = action_error + 0.01 * nll
        if "target_position" in batch.keys():
            # eq. 19 on the visual state estimate: x_v against the target the scaffold's label records
            # (in dm, so that a 10 cm miss costs 1)
            label = batch["target_position"].reshape(b * t, 3).float()
            miss = (step["estimate"] - label) * 10.0
            loss_task = loss_task + (miss**2).sum(-1).mean()
            if c.estimate_refinement:
                loss_task = loss_task + ESTIMATE_HUBER_WEIGHT * F.smooth_l1_loss(
                    step["estimate"] * 1000.0, label * 1000.0, beta=1.0)
            if c.target_filter:  # the fused estimate too: how much of the picture to take is learned here
                fused_miss = (step["fused_estimate"] - label) * 10.0
                loss_task = loss_task + (fused_miss**2).sum(-1).mean()
            if c.calibrated_uncertainty:  # Sigma_v: the Gaussian likelihood of the estimate's actual miss
                loss_task = loss_task + F.gaussian_nll_loss(step["estimate"].detach() * 10.0, label * 10.0,
                                                            step["estimate_log_var"].exp())
        terms = {}
        if self.yaw_head is not None and "target_yaw_error" in batch.keys():  # eq. 19 on the yaw estimate
            terms["loss_yaw"] = self.yaw_head.loss(step["yaw_vector"], batch["target_yaw_error"], weight=1.0)
            loss_task = loss_task + terms["loss_yaw"]
        loss_stab = self.stability_hinge(step, action.reshape(b * t, -1)).mean()
        image = self.perception.seen_image(obs["rgb"].reshape(b * t, *obs["rgb"].shape[2:]),
                                           obs["depth"].reshape(b * t, *obs["depth"].shape[2:]))
        reconstruction = self.decoder(per.feature_maps)
        loss_recon = F.mse_loss(reconstruction, F.adaptive_avg_pool2d(image, reconstruction.shape[-2:]))
        total = loss_task + c.lambda_1 * loss_stab + c.lambda_2 * loss_recon
        return TensorDict(loss=total, loss_task=loss_task, loss_stab=loss_stab, loss_recon=loss_recon,
                          w_v=step["w_v"].mean().detach(), **{name: term.detach() for name, term in terms.items()},
                          batch_size=[])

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

