"""Visual perception, eq. 5-7: features, keypoints in 3-D, and the visual uncertainty sigma_v.

A small CNN on the wrist camera's RGB-D image (eq. 5, f_v = phi(I_t; theta_v))
ends in ``num_keypoints`` feature maps. A spatial softmax over each map gives
a probability distribution over pixels, p(f_v), so its entropy H(p) is a
real entropy (log(HW) when uniform). Each pixel of the feature grid, with
its measured depth, is back-projected through the intrinsics
(eq. 6, p_c = K^-1 u d) and carried into the world frame with the camera
extrinsics; a keypoint is the p-weighted mean of those points, and the
p-weighted covariance of those points, Sigma_v, is how spread out it is.
sigma_v = H(p) + tr(Sigma_v) (eq. 7), averaged over the keypoints. Both
terms are put on a scale of order one, so that sigma_v and sigma_c meet in
UAAF's softmax on equal terms: H in units of its maximum log(hw) (1 for a
uniform map), tr in dm^2 (a 10 cm spread is 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix
from torch import nn


def spatial_softmax(logits: torch.Tensor) -> torch.Tensor:
    """(B, K, h, w) -> (B, K, h*w) probabilities over pixels per keypoint map."""
    return torch.softmax(logits.flatten(2), dim=-1)


def entropy(p: torch.Tensor) -> torch.Tensor:
    """Shannon entropy (nats) over the last dimension."""
    return -(p * torch.log(p.clamp(min=1e-12))).sum(-1)


WHITE_BALANCE = False
"""whether the learned methods read the wrist RGB white-balanced (:func:`gray_world`) unless told otherwise"""


def gray_world(rgb: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB in [0, 1] with each channel scaled to the picture's mean brightness (the grey-world white
    balance): a colour cast of the whole scene's light, one gain per channel, cancels, the brightness stays."""
    means = rgb.mean((-2, -1), keepdim=True)
    return rgb * (means.mean(-3, keepdim=True) / means.clamp(min=1e-3))


def pixel_grid(height: int, width: int, image_height: int, image_width: int, device=None) -> torch.Tensor:
    """(h*w, 2) pixel coordinates (u, v) in the full image of the centres of an h x w grid's cells."""
    v = (torch.arange(height, device=device, dtype=torch.float32) + 0.5) * image_height / height
    u = (torch.arange(width, device=device, dtype=torch.float32) + 0.5) * image_width / width
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu.flatten(), vv.flatten()], -1)


def normalize_pixels(pixels: torch.Tensor, intrinsic: torch.Tensor) -> torch.Tensor:
    """(B, K, 2) pixels -> normalised image coordinates ((u - c_x) / f_x, (v - c_y) / f_y) with K (B, 3, 3)."""
    f = torch.stack([intrinsic[:, 0, 0], intrinsic[:, 1, 1]], -1)[:, None]
    c = torch.stack([intrinsic[:, 0, 2], intrinsic[:, 1, 2]], -1)[:, None]
    return (pixels - c) / f


def back_project(pixels: torch.Tensor, depth: torch.Tensor, intrinsic: torch.Tensor) -> torch.Tensor:
    """Eq. 6, p_c = K^-1 [u, v, 1]^T d: pixels (B, P, 2), depth (B, P) in m, K (B, 3, 3) -> (B, P, 3), OpenCV camera
    frame. K is a pinhole's without skew (ManiSkill's cameras), so K^-1 is ((u - c_x) / f_x, (v - c_y) / f_y, 1):
    no solve at every step."""
    rays = torch.cat([normalize_pixels(pixels, intrinsic), torch.ones_like(pixels[..., :1])], -1)
    return rays * depth[..., None]


def camera_to_world(points: torch.Tensor, extrinsic_cv: torch.Tensor) -> torch.Tensor:
    """OpenCV camera-frame points (B, P, 3) to world, given world-to-camera extrinsics (B, 3, 4)."""
    rotation, translation = extrinsic_cv[:, :, :3], extrinsic_cv[:, :, 3]
    return (points - translation[:, None]) @ rotation


LEVEL_STRIDE = 4
"""pixels between the neighbours whose depth gives a pixel's surface normal in :func:`support_plane_up`: at one or
two, the depth's millimetre steps tilt the normals of the nearest surfaces by tenths of a degree"""
LEVEL_GATES_DEG = (10.0, 4.0)
"""the angles from the current estimate of up within which a normal counts as a horizontal surface's, one pass
each: the first from the reported rotation (a calibration error of a few degrees stays well inside it)"""
LEVEL_MIN_DEPTH = 0.12
"""m: nearer surfaces (the fingers, a held body) move with the camera and say nothing of the world's up"""
LEVEL_MIN_PIXELS = 64
"""horizontal-surface pixels below which the reported rotation is kept as it is"""


def support_plane_up(depth: torch.Tensor, intrinsic: torch.Tensor, prior_up: torch.Tensor,
                     stride: int = LEVEL_STRIDE, gates_deg: tuple[float, ...] = LEVEL_GATES_DEG,
                     min_depth: float = LEVEL_MIN_DEPTH) -> tuple[torch.Tensor, torch.Tensor]:
    """The world's up in the camera's (OpenCV) frame, measured from the horizontal surfaces in a depth image.

    depth (B, H, W) in m (0: no return); intrinsic (B, 3, 3); prior_up (B, 3): up as the reported extrinsics put
    it. Each pixel's normal is the cross product of its neighbours' differences ``stride`` pixels apart (area
    weighted, so that summing them fits the surfaces' common normal); the normals within each of ``gates_deg``
    of the current estimate are summed into the next. Returns (up (B, 3) unit, pixels counted in the last pass
    (B,)); where none count, up is the prior."""
    b, height, width = depth.shape
    s = stride
    v, u = torch.meshgrid(torch.arange(height, dtype=depth.dtype, device=depth.device) + 0.5,
                          torch.arange(width, dtype=depth.dtype, device=depth.device) + 0.5, indexing="ij")
    x = (u - intrinsic[:, 0, 2, None, None]) / intrinsic[:, 0, 0, None, None]
    y = (v - intrinsic[:, 1, 2, None, None]) / intrinsic[:, 1, 1, None, None]
    points = torch.stack([x * depth, y * depth, depth], -1)  # (B, H, W, 3)
    near = depth > min_depth
    across = points[:, s:-s, 2 * s:] - points[:, s:-s, :-2 * s]
    down = points[:, 2 * s:, s:-s] - points[:, :-2 * s, s:-s]
    seen = near[:, s:-s, 2 * s:] & near[:, s:-s, :-2 * s] & near[:, 2 * s:, s:-s] & near[:, :-2 * s, s:-s]
    normals = torch.cross(down, across, dim=-1)
    towards_camera = (normals * points[:, s:-s, s:-s]).sum(-1, keepdim=True) < 0
    normals = torch.where(towards_camera, normals, -normals) * seen[..., None]
    unit = F.normalize(normals, dim=-1)
    up, count = F.normalize(prior_up, dim=-1), torch.zeros(b, dtype=torch.long, device=depth.device)
    for gate in gates_deg:
        inlier = (unit * up[:, None, None]).sum(-1) > math.cos(math.radians(gate))
        count = inlier.sum((1, 2))
        summed = (normals * inlier[..., None]).sum((1, 2))
        up = torch.where((count > 0)[:, None], F.normalize(summed, dim=-1), up)
    return up, count


def levelled_extrinsic(depth_mm: torch.Tensor, intrinsic: torch.Tensor, extrinsic_cv: torch.Tensor,
                       min_pixels: int = LEVEL_MIN_PIXELS) -> torch.Tensor:
    """World-to-camera extrinsics (B, 3, 4) whose rotation is turned, about the camera's centre, by the least
    rotation that makes the up they put in the camera frame the up that the depth's horizontal surfaces show
    (:func:`support_plane_up`; the table and what stands on it are level).

    A camera's calibration error turns what it sees about the camera: the camera's tilt is observable this
    way, its turn about the vertical is not and stays as reported. depth_mm (B, H, W, 1) or (B, H, W), int or
    float mm. Where fewer than ``min_pixels`` pixels see a horizontal surface, the extrinsics are returned as
    they are."""
    depth = depth_mm.double()
    depth = (depth[..., 0] if depth.dim() == 4 else depth) / 1000.0
    extrinsic = extrinsic_cv.double()
    rotation_cw, translation = extrinsic[:, :, :3], extrinsic[:, :, 3]
    up_world = rotation_cw.new_tensor([0.0, 0.0, 1.0])
    reported_up = rotation_cw @ up_world  # world up in the camera frame, as reported
    seen_up, count = support_plane_up(depth, intrinsic.double(), reported_up)
    # R_cw' maps the world up onto the seen up: R_cw' = R_cw R, R the least world rotation taking up to R_cw^T seen
    target = (rotation_cw.transpose(1, 2) @ seen_up[..., None])[..., 0]
    axis = torch.cross(up_world.expand_as(target), target, dim=-1)
    sin, cos = axis.norm(dim=-1), (target * up_world).sum(-1)
    turn = axis_angle_to_matrix(F.normalize(axis, dim=-1) * torch.atan2(sin, cos)[:, None])
    rotation = torch.where((count >= min_pixels)[:, None, None], rotation_cw @ turn, rotation_cw)
    centre = -(rotation_cw.transpose(1, 2) @ translation[..., None])[..., 0]
    levelled = torch.cat([rotation, -(rotation @ centre[..., None])], -1)
    return levelled.to(extrinsic_cv.dtype)


@dataclass
class PerceptionOutput:
    features: torch.Tensor  # f_v (B, d_v)
    keypoints_world: torch.Tensor  # (B, K, 3) m
    keypoints_pixel: torch.Tensor  # (B, K, 2) image coordinates
    keypoint_depth: torch.Tensor  # (B, K) m
    probabilities: torch.Tensor  # p(f_v) (B, K, h*w)
    entropy: torch.Tensor  # H(p) / log(hw) (B,), mean over keypoints
    covariance_trace: torch.Tensor  # tr(Sigma_v) (B,), dm^2, mean over keypoints
    sigma_v: torch.Tensor  # eq. 7 (B,)
    feature_maps: torch.Tensor  # (B, C, h, w), input of the reconstruction decoder


KEYPOINT_CELLS = (2, 4)
"""the keypoint grid's cell sizes (image pixels a side) the perception CNN's strides give"""


def check_keypoint_cell(cell: int, name: str = "cell") -> None:
    """A ValueError naming ``name`` unless ``cell`` is one of :data:`KEYPOINT_CELLS`."""
    if cell not in KEYPOINT_CELLS:
        raise ValueError(f"{name} must be one of {KEYPOINT_CELLS} pixels, got {cell!r}")


class VisualPerception(nn.Module):
    """Eq. 5-7 on one RGB-D camera. Input: rgb uint8 (B, H, W, 3), depth int16 mm (B, H, W, 1),
    intrinsic (B, 3, 3), extrinsic_cv (B, 3, 4). ``white_balance``: the RGB goes in through :func:`gray_world`.
    ``cell``: image pixels per side of a cell of the keypoint grid (:data:`KEYPOINT_CELLS`; 4: a 16 x 16 grid at
    64 px), the finest step in which a keypoint's pixel is back-projected."""

    def __init__(self, num_keypoints: int = 16, channels: int = 32, feature_dim: int = 64,
                 white_balance: bool = False, cell: int = 4):
        super().__init__()
        check_keypoint_cell(cell)
        self.num_keypoints = num_keypoints
        self.white_balance = white_balance
        self.trunk = nn.Sequential(
            nn.Conv2d(4, channels, 5, stride=2, padding=2), nn.GroupNorm(4, channels), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=cell // 2, padding=1), nn.GroupNorm(4, channels), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=1, padding=1), nn.GroupNorm(4, channels), nn.ReLU(),
        )
        self.keypoint_logits = nn.Conv2d(channels, num_keypoints, 1)
        self.project = nn.Sequential(nn.Linear(num_keypoints * 7 + channels, feature_dim), nn.ReLU(),
                                     nn.Linear(feature_dim, feature_dim))
        self.feature_dim = feature_dim
        self.channels = channels

    @staticmethod
    def image_tensor(rgb: torch.Tensor, depth_mm: torch.Tensor, white_balance: bool = False) -> torch.Tensor:
        """(B, 4, H, W) float: RGB in [0, 1] (white-balanced by :func:`gray_world` if asked), depth in m."""
        rgb = rgb.float().permute(0, 3, 1, 2) / 255.0
        if white_balance:
            rgb = gray_world(rgb)
        depth = depth_mm.float().permute(0, 3, 1, 2) / 1000.0
        return torch.cat([rgb, depth], 1)

    def seen_image(self, rgb: torch.Tensor, depth_mm: torch.Tensor) -> torch.Tensor:
        """:meth:`image_tensor` as this perception reads its camera (white-balanced or not)."""
        return self.image_tensor(rgb, depth_mm, self.white_balance)

    def forward(self, rgb: torch.Tensor, depth_mm: torch.Tensor, intrinsic: torch.Tensor,
                extrinsic_cv: torch.Tensor) -> PerceptionOutput:
        image = self.seen_image(rgb, depth_mm)
        b, _, height, width = image.shape
        maps = self.trunk(image)
        logits = self.keypoint_logits(maps)
        h, w = logits.shape[-2:]
        p = spatial_softmax(logits)  # (B, K, h*w)
        # measured depth per grid cell: the nearest valid return in the cell (0 = dropout)
        depth = image[:, 3:4]
        valid = depth > 0
        cell_depth = -F.adaptive_max_pool2d(torch.where(valid, -depth, torch.full_like(depth, -10.0)), (h, w))
        cell_depth = torch.where(cell_depth >= 10.0, torch.zeros_like(cell_depth), cell_depth).flatten(1)  # (B, h*w)
        pixels = pixel_grid(h, w, height, width, image.device).expand(b, -1, -1)
        points = camera_to_world(back_project(pixels, cell_depth, intrinsic.float()), extrinsic_cv.float())
        mean = torch.einsum("bkp,bpc->bkc", p, points)
        spread = points[:, None] - mean[:, :, None]  # (B, K, P, 3)
        covariance_trace = (p * (spread**2).sum(-1)).sum(-1) * 100.0  # dm^2
        keypoint_pixel = torch.einsum("bkp,bpc->bkc", p, pixels)
        keypoint_depth = torch.einsum("bkp,bp->bk", p, cell_depth)
        h_p = entropy(p)
        pooled = maps.mean((2, 3))
        features = self.project(torch.cat([mean.flatten(1), (keypoint_pixel / max(height, width)).flatten(1),
                                           keypoint_depth, h_p / math.log(h * w), pooled], 1))
        h_mean, tr_mean = h_p.mean(1) / math.log(h * w), covariance_trace.mean(1)
        return PerceptionOutput(features=features, keypoints_world=mean, keypoints_pixel=keypoint_pixel,
                                keypoint_depth=keypoint_depth, probabilities=p, entropy=h_mean,
                                covariance_trace=tr_mean, sigma_v=h_mean + tr_mean, feature_maps=maps)
