"""Control, eq. 3-4 and 8-12: impedance, sliding surface, sliding-mode law, extended visual error, V and sigma_c.

Convention. The task controller takes a position step per control step,
so the arm is velocity-commanded: the branch computes the TCP acceleration
``u`` (m/s^2) and hands over the velocity ``v_cmd = xdot + u dt``. The
nominal model is that the arm reaches ``v_cmd`` within the step. With
e = x_d - x for a target that does not move, edot = -xdot and eddot = -u, so
for the surface s = edot + lambda e (eq. 9)

    sdot = -u - lambda xdot.

The law (eq. 10) is u = u_eq + K_s sat(s / phi) with the equivalent control
u_eq = -lambda xdot + s / dt, which reaches the surface within one control
step under the nominal model. Then sdot = -s / dt - K_s sat(s / phi), hence
Vdot = s^T sdot = -||s||^2 / dt - K_s s^T sat(s / phi) <= 0, and
Vdot <= -eta ||s|| outside the boundary layer whenever K_s >= eta (eq. 4).
Written out, v_cmd = lambda e_f - lambda dt xdot + K_s dt sat(s / phi):
on the surface the arm closes the error at the rate lambda. The paper's sgn
is replaced by sat(s / phi), a boundary layer of width phi, which removes
chattering; inside it the law is linear in s. (The paper writes
-K_s sgn(s) for its sign convention of u.) The command is limited smoothly
to a learned speed v_max, v_cmd <- v_max tanh(v_cmd / v_max), per axis.

Impedance (eq. 8), M_d eddot + D_d edot + K_d e = F_e, is used in its
quasi-static form: a contact force F_e shifts the error the arm accepts by
K_d^-1 F_e, e_c = e - K_d^-1 F_e, so the arm yields to contact instead of
pushing through it.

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


def normalize_pixels(pixels: torch.Tensor, intrinsic: torch.Tensor) -> torch.Tensor:
    """(B, K, 2) pixels -> normalised image coordinates with K (B, 3, 3)."""
    f = torch.stack([intrinsic[:, 0, 0], intrinsic[:, 1, 1]], -1)[:, None]
    c = torch.stack([intrinsic[:, 0, 2], intrinsic[:, 1, 2]], -1)[:, None]
    return (pixels - c) / f


def visual_error_correction(normalized: torch.Tensor, desired: torch.Tensor, depth: torch.Tensor,
                            camera_rotation: torch.Tensor) -> torch.Tensor:
    """R_wc J_v^+ (s_v - s_v*) of eq. 11, (B, 3) in the world frame."""
    jacobian = point_interaction_matrix(normalized, depth)
    feature_error = (normalized - desired).flatten(1)[..., None]  # (B, 2K, 1)
    camera_motion = torch.linalg.pinv(jacobian) @ feature_error
    return (camera_rotation @ camera_motion)[..., 0]


def lyapunov(s: torch.Tensor) -> torch.Tensor:
    """Eq. 3, V = 1/2 s^T s, (B,)."""
    return 0.5 * (s**2).sum(-1)


def lyapunov_hinge(v_dot: torch.Tensor, s: torch.Tensor, eta: float) -> torch.Tensor:
    """Eq. 20, L_stab = max(0, Vdot + eta ||s||), per sample: zero wherever eq. 4 holds."""
    return F.relu(v_dot + eta * torch.linalg.norm(s, dim=-1))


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
    """Eq. 8-12 with learnable positive gains (diagonal lambda, K_s, K_d; boundary layer phi; speed limit v_max)."""

    def __init__(self, lam: float = 20.0, switching_gain: float = 0.5, stiffness: float = 300.0,
                 boundary: float = 0.05, dt: float = 0.05, feature_dim: int = 64, max_speed: float = 0.5):
        super().__init__()
        inv = lambda v: torch.log(torch.expm1(torch.tensor(float(v))))  # softplus^-1
        self.raw_lam = nn.Parameter(inv(lam).repeat(3))
        self.raw_switching = nn.Parameter(inv(switching_gain).repeat(3))
        self.raw_stiffness = nn.Parameter(inv(stiffness).repeat(3))
        self.raw_boundary = nn.Parameter(inv(boundary))
        self.raw_max_speed = nn.Parameter(inv(max_speed))
        self.dt = dt
        self.log_var_head = nn.Sequential(nn.Linear(9, feature_dim), nn.ReLU(), nn.Linear(feature_dim, 3))

    @property
    def lam(self) -> torch.Tensor:
        return F.softplus(self.raw_lam)

    def forward(self, x: torch.Tensor, x_dot: torch.Tensor, x_d: torch.Tensor, force: torch.Tensor,
                visual_correction: torch.Tensor | None = None) -> ControlOutput:
        lam, k_s, k_d = self.lam, F.softplus(self.raw_switching), F.softplus(self.raw_stiffness)
        phi = F.softplus(self.raw_boundary)
        e = x_d - x
        e_c = e - force / k_d  # eq. 8, quasi-static
        e_f = e_c if visual_correction is None else e_c - visual_correction  # eq. 11
        e_dot = -x_dot
        s = e_dot + lam * e_f  # eq. 9
        u = -lam * x_dot + s / self.dt + k_s * saturate(s / phi)  # eq. 10, u_eq + switching
        v_max = F.softplus(self.raw_max_speed)
        v_cmd = v_max * torch.tanh((x_dot + u * self.dt) / v_max)
        grad_norm = torch.linalg.norm(lam * s, dim=-1)
        log_var = self.log_var_head(torch.cat([e_f, x_dot, force], -1)).clamp(-12, 6)
        step_dm = self.dt * 10.0  # m/s -> dm per control step
        sigma_c = grad_norm * self.dt * step_dm + log_var.exp().sum(-1) * step_dm**2  # eq. 12
        return ControlOutput(u=u, v_cmd=v_cmd, s=s, V=lyapunov(s), e_f=e_f, grad_V_norm=grad_norm,
                             log_var=log_var, sigma_c=sigma_c, lam=lam)
