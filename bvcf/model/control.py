"""Control, eq. 3-4 and 8-12: impedance, sliding surface, sliding-mode law, extended visual error, V and sigma_c.

Convention. The task controller takes a position step per control step, so
the arm is velocity-commanded: the branch hands over a TCP velocity ``v_cmd``
for the next control step of ``dt`` seconds, and the nominal model is the
discrete integrator x[k+1] = x[k] + dt v[k - d], with d steps of action delay (the
task's FIFO: 0 at ``none``, 1 at ``moderate``, 2 at ``strong``). With e = x_d - x for
a target that does not move and the measured velocity xdot, the sliding
surface (eq. 9) is

    s = edot + lambda e_f = lambda e_f - xdot.

The law (eq. 10, velocity form) is v_cmd = lambda_s e_f + K_s sat(s / phi):
a servo at the rate lambda_s plus the switching term, with the paper's sgn
replaced by sat(s / phi), a boundary layer of width phi (m/s) that removes
chattering.

Discrete-time conditions (the branch runs at dt = 50 ms, so a
continuous-time derivation does not hold: the one-step equivalent control
u_eq = s / dt is a deadbeat loop gain of 1, whose pole moves to -1.6 under
one step of delay). Write g_s = lambda_s dt and g = lambda dt, and neglect
the switching term (K_s is small, a robustness margin):

- d = 0: e[k+1] = (1 - g_s) e[k], monotone without overshoot for 0 < g_s <= 1;
- d = 1: e[k+1] = e[k] - g_s e[k-1], characteristic z^2 - z + g_s = 0, real
  positive poles p = (1 +- sqrt(1 - 4 g_s)) / 2 iff g_s <= 1/4, so the error
  decays monotonically without overshoot;
- d steps: z^(d+1) - z^d + g_s = 0, whose dominant poles stay real up to
  g_s = d^d / (d + 1)^(d + 1) (:func:`max_servo_gain`: 1/4 at d = 1, 4/27 at
  d = 2), where they meet at z = d / (d + 1); past it they turn complex
  (0.70 +- 0.26j at g_s = 0.22, d = 2) and the error overshoots. lambda_s is
  parametrised to keep g_s below the bound of the delay the branch is
  designed for (``delay_steps``), starting at 0.88 of it;
- V = 1/2 s^T s (eq. 3) must not grow (eq. 4 in discrete form). From rest,
  s = lambda e >= 0; it stays >= 0 and shrinks while the arm is slower than
  the surface's rate, lambda e >= xdot, and the velocity falls by no more
  than 1 / (1 + g) per step: s[k] - s[k+1] = (1 + g) xdot[k+1] - xdot[k].
  The servo's velocity falls by its slowest pole p per step (1 - g_s, or
  the larger root above), so the condition is g >= 1 / p - 1; lambda is
  parametrised as lambda = (1 + softplus(.)) / dt >= 1 / dt, which meets it
  for every gain within the bound (p >= 1/2 at d = 1 and p >= 2/3 at d = 2, so
  1 / p - 1 <= 1). The state then reaches the surface
  from one side, never crossing it: a reaching law chosen for the discrete
  loop in place of the continuous equivalent control. lambda = 1 / dt is
  also the surface the demonstrations' own servo (half the remaining error
  per step) slides on, so L_stab does not pull against behaviour cloning.

The command is limited smoothly to a learned speed v_max,
v_cmd <- v_max tanh(v_cmd / v_max), per axis.

Impedance (eq. 8), M_d eddot + D_d edot + K_d e = F_e, is used in its
quasi-static form: a contact force F_e shifts the error the arm accepts by
K_d^-1 F_e, e_c = e - K_d^-1 F_e, so the arm yields to contact instead of
pushing through it. The wrist sensor reports the wrench in the flange frame;
it is rotated into the world frame (the frame of e) with the TCP's
orientation, which the flange shares. Only contact moves the target: the
part of ||F|| within a deadband of ``force_deadband`` newtons (the weight
of a held object, up to half a kilogram, and the tool's inertial transients
while it accelerates) is removed first, so free-space motion and holding
an object leave the impedance target where it is. The yield is bounded,
smoothly, to ``max_yield``: pressing on the table or an object can reach
hundreds of newtons in the simulator, which K_d^-1 F alone would turn into a
target half a metre away. ``max_yield = 0`` turns the yield off; BVCF's
config chooses (``BVCFConfig.impedance_yield``, off by default; what it
measured is in docs/experiments.md).

Extended error (eq. 11): e_f = e_c - R_wc J_v^+ (s_v - s_v*), with s_v the
keypoints' normalised image coordinates, s_v* their learned desired values,
J_v the interaction matrix of point features (translation columns), J_v^+
its Moore-Penrose pseudo-inverse, and R_wc the camera's rotation to world.

sigma_c = ||grad_x V|| + tr(Sigma_c) (eq. 12): grad_x V = -lambda s (since
de/dx = -I), and Sigma_c is a learned diagonal covariance of the control
command (a log-variance head trained by the Gaussian likelihood of the
demonstrated motion). Both terms are put on the scale of sigma_v (order
one): in dm of TCP motion per control step, ||grad_x V|| dt^2 and
tr(Sigma_c) dt^2, times 10 and 100; otherwise the gain lambda alone would
push UAAF's softmax to one side.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


def saturate(x: torch.Tensor) -> torch.Tensor:
    """sat(x) = clip(x, -1, 1), the boundary-layer replacement of sgn."""
    return x.clamp(-1.0, 1.0)


def point_interaction_matrix(normalized: torch.Tensor, depth: torch.Tensor, rotation: bool = False) -> torch.Tensor:
    """Image Jacobian of point features (Chaumette and Hutchinson 2006, eq. 11).

    normalized: (B, K, 2) coordinates x = (u - c_x) / f_x, y = (v - c_y) / f_y; depth (B, K) m.
    Returns (B, 2K, 3): d(x, y)/dt = L v_camera for a camera translating with v_camera
    (rows [-1/Z, 0, x/Z] and [0, -1/Z, y/Z]); with ``rotation``, (B, 2K, 6) for the twist
    (v, omega), the rows continuing [x y, -(1 + x^2), y] and [1 + y^2, -x y, -x]."""
    z = depth.clamp(min=1e-3)
    x, y = normalized[..., 0], normalized[..., 1]
    zero = torch.zeros_like(z)
    row_x = [-1 / z, zero, x / z]
    row_y = [zero, -1 / z, y / z]
    if rotation:
        row_x += [x * y, -(1 + x * x), y]
        row_y += [1 + y * y, -x * y, -x]
    return torch.stack([torch.stack(row_x, -1), torch.stack(row_y, -1)], 2).flatten(1, 2)


def visual_error_correction(normalized: torch.Tensor, desired: torch.Tensor, depth: torch.Tensor,
                            camera_rotation: torch.Tensor) -> torch.Tensor:
    """R_wc J_v^+ (s_v - s_v*) of eq. 11, (B, 3) in the world frame."""
    jacobian = point_interaction_matrix(normalized, depth)
    feature_error = (normalized - desired).flatten(1)[..., None]  # (B, 2K, 1)
    # J^+ e for a J of full column rank (3 columns, 2K >= 6 rows), as the normal equations: a 3 x 3 solve is
    # a tenth of the time of pinv's SVD at batch 1, and the same to float precision
    transposed = jacobian.transpose(-1, -2)
    normal = transposed @ jacobian
    ridge = 1e-7 * normal.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * torch.eye(3, device=normal.device)
    camera_motion = torch.linalg.solve(normal + ridge, transposed @ feature_error)
    return (camera_rotation @ camera_motion)[..., 0]


def lyapunov(s: torch.Tensor) -> torch.Tensor:
    """Eq. 3, V = 1/2 s^T s, (B,)."""
    return 0.5 * (s**2).sum(-1)


def lyapunov_hinge(v_dot: torch.Tensor, s: torch.Tensor, eta: float, boundary: torch.Tensor | float = 0.0
                   ) -> torch.Tensor:
    """Eq. 20, L_stab = max(0, Vdot + eta ||s||), per sample: zero wherever eq. 4 holds. Inside the
    boundary layer (||s|| <= ``boundary``) the reaching condition is Vdot <= 0 alone: a linear decay there has
    Vdot of order ||s||^2, which no eta ||s|| can bound as s goes to 0."""
    norm = torch.linalg.norm(s, dim=-1)
    return F.relu(v_dot + eta * norm * (norm > boundary).float())


def wrench_to_world(force_flange: torch.Tensor, tcp_quaternion: torch.Tensor) -> torch.Tensor:
    """(B, 3) flange-frame force -> world frame, with the TCP's wxyz orientation (the flange's)."""
    from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

    return (quaternion_to_matrix(tcp_quaternion) @ force_flange[..., None])[..., 0]


def contact_force(force_world: torch.Tensor, deadband: float) -> torch.Tensor:
    """The force beyond a deadband of ``deadband`` N in magnitude, same direction (0 within it)."""
    norm = torch.linalg.norm(force_world, dim=-1, keepdim=True)
    return force_world * (F.relu(norm - deadband) / norm.clamp(min=1e-9))


def softplus_inverse(value: float) -> torch.Tensor:
    """softplus^-1(v) = v + log(1 - exp(-v)), finite for large v (log(expm1(v)) overflows float32 past 88)."""
    v = torch.tensor(float(value), dtype=torch.float64)
    return (v + torch.log(-torch.expm1(-v))).float()


def max_servo_gain(delay_steps: int) -> float:
    """The largest per-step servo gain lambda_s dt whose dominant poles stay real under ``delay_steps`` steps of
    action delay: d^d / (d + 1)^(d + 1) (1 without delay)."""
    if delay_steps < 0:
        raise ValueError(f"delay_steps must be >= 0, got {delay_steps}")
    d = delay_steps
    return 1.0 if d == 0 else d**d / (d + 1) ** (d + 1)


@dataclass
class ControlOutput:
    u: torch.Tensor  # commanded TCP acceleration (B, 3)
    v_cmd: torch.Tensor  # commanded TCP velocity (B, 3)
    s: torch.Tensor  # sliding surface (B, 3)
    V: torch.Tensor  # (B,)
    e_f: torch.Tensor  # extended error (B, 3)
    grad_V_norm: torch.Tensor  # ||grad_x V|| (B,)
    log_var: torch.Tensor  # log diag(Sigma_c) (B, 3)
    sigma_c: torch.Tensor  # eq. 12 (B,)
    lam: torch.Tensor  # lambda (3,)


class SlidingModeImpedance(nn.Module):
    """Eq. 8-12 with learnable gains: the servo rate lambda_s (lambda_s dt below :func:`max_servo_gain` of
    ``delay_steps``), the surface slope lambda >= 1 / dt, K_s, K_d (positive, diagonal), the boundary layer phi
    and the speed limit v_max. ``servo_gain`` (lambda_s dt at the start) defaults to 0.88 of the bound."""

    def __init__(self, servo_gain: float | None = None, surface_margin: float = 0.01, switching_gain: float = 0.002,
                 stiffness: float = 1000.0, boundary: float = 0.05, dt: float = 0.05, feature_dim: int = 64,
                 max_speed: float = 0.5, force_deadband: float = 5.0, max_yield: float = 0.005,
                 delay_steps: int = 2):
        super().__init__()
        self.max_gain = max_servo_gain(delay_steps)
        servo_gain = 0.88 * self.max_gain if servo_gain is None else servo_gain
        if not 0 < servo_gain < self.max_gain:
            raise ValueError(f"servo_gain (lambda_s dt) must be in (0, {self.max_gain:.4g}) for {delay_steps} "
                             f"steps of delay, got {servo_gain}")
        inv = softplus_inverse
        logit = lambda p: torch.log(torch.tensor(p / (1 - p)))
        self.raw_servo = nn.Parameter(logit(servo_gain / self.max_gain).repeat(3))
        self.raw_lam = nn.Parameter(inv(surface_margin).repeat(3))
        self.raw_switching = nn.Parameter(inv(switching_gain).repeat(3))
        self.raw_stiffness = nn.Parameter(inv(stiffness).repeat(3))
        self.raw_boundary = nn.Parameter(inv(boundary))
        self.raw_max_speed = nn.Parameter(inv(max_speed))
        self.dt = dt
        self.force_deadband = force_deadband
        self.max_yield = max_yield
        self.log_var_head = nn.Sequential(nn.Linear(9, feature_dim), nn.ReLU(), nn.Linear(feature_dim, 3))

    @property
    def lam(self) -> torch.Tensor:
        """The surface slope lambda (1/s), >= 1 / dt."""
        return (1.0 + F.softplus(self.raw_lam)) / self.dt

    @property
    def servo_rate(self) -> torch.Tensor:
        """lambda_s (1/s), with lambda_s dt below the delay's bound."""
        return self.max_gain * torch.sigmoid(self.raw_servo) / self.dt

    @property
    def boundary(self) -> torch.Tensor:
        return F.softplus(self.raw_boundary)

    def sliding_surface(self, x: torch.Tensor, x_dot: torch.Tensor, x_d: torch.Tensor, force_world: torch.Tensor,
                        visual_correction: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(e_f, s) of eq. 8, 9 and 11."""
        k_d = F.softplus(self.raw_stiffness)
        e_c = x_d - x
        if self.max_yield > 0:
            yield_ = contact_force(force_world, self.force_deadband) / k_d  # eq. 8, quasi-static
            e_c = e_c - self.max_yield * torch.tanh(yield_ / self.max_yield)
        e_f = e_c if visual_correction is None else e_c - visual_correction  # eq. 11
        return e_f, self.lam * e_f - x_dot  # eq. 9, edot = -xdot

    def forward(self, x: torch.Tensor, x_dot: torch.Tensor, x_d: torch.Tensor, force_world: torch.Tensor,
                visual_correction: torch.Tensor | None = None) -> ControlOutput:
        """``force_world``: the wrist force in the world frame (:func:`wrench_to_world`)."""
        lam, k_s, phi = self.lam, F.softplus(self.raw_switching), self.boundary
        e_f, s = self.sliding_surface(x, x_dot, x_d, force_world, visual_correction)
        v = self.servo_rate * e_f + k_s * saturate(s / phi)  # eq. 10, velocity form
        v_max = F.softplus(self.raw_max_speed)
        v_cmd = v_max * torch.tanh(v / v_max)
        grad_norm = torch.linalg.norm(lam * s, dim=-1)
        log_var = self.log_var_head(torch.cat([e_f, x_dot, force_world], -1)).clamp(-12, 6)
        step_dm = self.dt * 10.0  # m/s -> dm per control step
        sigma_c = grad_norm * self.dt * step_dm + log_var.exp().sum(-1) * step_dm**2  # eq. 12
        u = (v_cmd - x_dot) / self.dt  # the TCP acceleration the command asks for
        return ControlOutput(u=u, v_cmd=v_cmd, s=s, V=lyapunov(s), e_f=e_f, grad_V_norm=grad_norm,
                             log_var=log_var, sigma_c=sigma_c, lam=lam)
