"""One recording in the web app's 3-D scene: the UR5e from its URDF, the task's bodies, the reference path and
the executed TCP path coloured by the vision weight w_v."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import viser
from viser.extras import ViserUrdf

from bvcf.agents.ur5e.urdf import urdf_path
from bvcf.data.recording import Recording

from .colors import weight_colors
from .plots import series

SLOT_OFFSET = np.array([0.0, 1.4, 0.0])  # m between the two episodes of a side-by-side view


class EpisodeView:
    """One recording in the 3-D scene, under ``/slot<k>``, shifted by ``offset``."""

    def __init__(self, server: viser.ViserServer, slot: int, offset: np.ndarray):
        self.server, self.root, self.offset = server, f"/slot{slot}", offset
        self._forget()

    def _forget(self) -> None:
        """No scene nodes: the state before the first ``show`` and after ``clear``."""
        self.recording: Optional[Recording] = None
        self.robot: Optional[ViserUrdf] = None
        self.base = None
        self.objects: dict[str, object] = {}
        self.path = self.reference = self.tcp_marker = None
        self.joint_order: list[int] = []

    def show(self, recording: Recording) -> None:
        scene = self.server.scene
        names = sorted(o.name for o in recording.objects)
        if self.robot is None:
            self.base = scene.add_frame(f"{self.root}/robot", show_axes=False)
            self.robot = ViserUrdf(self.server, Path(urdf_path()), root_node_name=f"{self.root}/robot")
        if sorted(self.objects) != names:
            for handle in self.objects.values():
                handle.remove()
            self.objects = {o.name: scene.add_mesh_simple(f"{self.root}/objects/{o.name}", o.vertices, o.faces,
                                                          color=tuple(int(255 * c) for c in o.color[:3]),
                                                          opacity=float(o.color[3]) if o.color[3] < 1 else None)
                            for o in recording.objects}
        self.base.position = recording.robot_base[:3] + self.offset
        self.base.wxyz = recording.robot_base[3:7]
        if self.reference is not None:
            self.reference.remove()
        path = recording.reference_path
        if len(path) >= 2:
            segments = np.stack([path[:-1], path[1:]], 1) + self.offset
            self.reference = scene.add_line_segments(f"{self.root}/reference_path", segments,
                                                     colors=(150, 150, 150), thickness=4, thickness_units="screen")
        if self.tcp_marker is None:
            self.tcp_marker = scene.add_icosphere(f"{self.root}/tcp", radius=0.008, color=(20, 20, 20))
        names = recording.meta.get("joint_names", [])
        self.joint_order = [names.index(j) if j in names else -1 for j in self.robot.get_actuated_joint_names()]
        self.recording = recording

    def set_step(self, step: int) -> None:
        r = self.recording
        if r is None:
            return
        t = r.clamp_step(step)
        q = r.qpos[t]
        self.robot.update_cfg(np.array([q[i] if i >= 0 else 0.0 for i in self.joint_order]))
        for obj in r.objects:
            self.objects[obj.name].position = obj.poses[t, :3] + self.offset
            self.objects[obj.name].wxyz = obj.poses[t, 3:7]
        self.tcp_marker.position = r.tcp[t, :3] + self.offset
        if self.path is not None:
            self.path.remove()
            self.path = None
        if t >= 1:
            points = r.tcp[: t + 1, :3] + self.offset
            segments = np.stack([points[:-1], points[1:]], 1)
            w_v = series(r, "w_v")
            colors = weight_colors(w_v[1 : t + 1] if w_v is not None else np.full(t, np.nan))
            self.path = self.server.scene.add_line_segments(
                f"{self.root}/tcp_path", segments, colors=np.repeat(colors[:, None], 2, 1), thickness=6,
                thickness_units="screen")

    def clear(self) -> None:
        for handle in [*self.objects.values(), self.path, self.reference, self.tcp_marker]:
            if handle is not None:
                handle.remove()
        if self.robot is not None:
            self.robot.remove()
            self.base.remove()
        self._forget()
