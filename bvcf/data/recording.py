"""Episode recordings: the one schema that evaluation writes and the web app reads.

A recording is one HDF5 file per episode (``*.h5``):

- attributes: ``schema`` (:data:`SCHEMA_VERSION`), ``meta`` (JSON: method,
  task, disturbance, seed, success, completion_time, path_deviation (mean,
  mm), peak_contact_force, control_dt, joint_names, image_stride, checkpoint, and setting where the task
  ran in a narrowed setting: its ``objects`` / ``pose_scale`` gym.make kwargs);
- per control step t = 0..T-1, the state *before* the step's action:
  ``qpos`` (T, J), ``tcp`` (T, 7: position, wxyz), ``ft_wrench`` (T, 6),
  ``action`` (T, A), ``path_deviation`` (T,) mm to the reference path,
  ``success`` (T,) after the step;
- ``reference_path`` (P, 3) and ``robot_base`` (7,);
- ``events/<name>`` (T,) bool, the disturbance events of
  :data:`bvcf.tasks.disturbances.EVENTS`;
- ``diagnostics/<name>`` (T, ...) what the policy reported (``w_v``, ``w_c``,
  ``sigma_v``, ``sigma_c``, ``V``, ``attention`` (T, heads, nodes, nodes),
  ``keypoints``, ``visual_target``, ``yaw_turn`` (rad the policy's yaw head says the held body must still turn
  about the vertical)); absent for methods that have none;
- ``objects/<name>/{vertices, faces, color, poses (T, 7)}``: the task's
  bodies (table, object, fixture, markers) as meshes in their own frame;
- ``images/<camera>/{steps (Ti,), rgb (Ti, H, W, 3) uint8, depth (Ti, H, W)
  uint16 mm}``, every ``image_stride``-th step, to keep files small.

:class:`EpisodeRecorder` fills one from a running
:class:`bvcf.envs.ManiSkillTorchRLEnv`; :func:`load_recording` reads one
back and raises :class:`RecordingError` naming the file when it cannot.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import h5py
import numpy as np
import torch
from tensordict import TensorDictBase

from bvcf.files import hdf5_external_reference, temporary_path
from bvcf.tasks.base import distance_to_polyline
from bvcf.tasks.disturbances import EVENTS

SCHEMA_VERSION = 2
"""2: the path deviation is named ``path_deviation`` (schema 1 called it ``trajectory_error``; still read)"""
READABLE_SCHEMAS = (1, SCHEMA_VERSION)
DIAGNOSTICS = ("w_v", "w_c", "sigma_v", "sigma_c", "V", "attention", "keypoints", "visual_target", "yaw_turn")
SKIPPED_ACTORS = ("floor",)  # the web app draws its own ground grid
CAMERAS = {"wrist_camera": ("rgb", "depth"), "scene_camera": ("scene_rgb", "scene_depth")}


class RecordingError(ValueError):
    """A recording that is missing, corrupt or of another schema; the message names the file."""


@dataclass
class SceneObject:
    name: str
    vertices: np.ndarray  # (V, 3) in the body frame
    faces: np.ndarray  # (F, 3)
    color: np.ndarray  # (4,) RGBA in [0, 1]
    poses: np.ndarray  # (T, 7) position + wxyz


@dataclass
class CameraImages:
    steps: np.ndarray  # (Ti,) control steps the images were taken at
    rgb: np.ndarray  # (Ti, H, W, 3) uint8
    depth: np.ndarray  # (Ti, H, W) uint16 mm

    def index_at(self, step: int) -> int:
        """Index of the latest image taken at or before ``step``."""
        return max(0, int(np.searchsorted(self.steps, step, side="right")) - 1)


@dataclass
class Recording:
    meta: dict
    qpos: np.ndarray
    tcp: np.ndarray
    ft_wrench: np.ndarray
    action: np.ndarray
    path_deviation: np.ndarray
    success: np.ndarray
    reference_path: np.ndarray
    robot_base: np.ndarray
    events: dict[str, np.ndarray] = field(default_factory=dict)
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    objects: list[SceneObject] = field(default_factory=list)
    images: dict[str, CameraImages] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def time(self) -> np.ndarray:
        """(T,) seconds of each step."""
        return np.arange(len(self)) * float(self.meta.get("control_dt", 0.05))

    def clamp_step(self, step: int) -> int:
        return int(min(max(step, 0), max(len(self) - 1, 0)))

    def event_intervals(self, name: str) -> list[tuple[int, int]]:
        """[start, end) step ranges during which an event lasts (none for an unknown event)."""
        flags = np.asarray(self.events.get(name, np.zeros(0, bool)), dtype=bool)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))
        return list(zip(edges[::2].tolist(), edges[1::2].tolist()))

    def event_steps(self, name: str) -> np.ndarray:
        """Steps at which an event begins (rising edges)."""
        return np.array([start for start, _ in self.event_intervals(name)], dtype=np.int64)

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_path(path)
        with h5py.File(tmp, "w") as f:
            f.attrs["schema"] = SCHEMA_VERSION
            f.attrs["meta"] = json.dumps(self.meta)
            for name in ("qpos", "tcp", "ft_wrench", "action", "path_deviation", "success", "reference_path",
                         "robot_base"):
                f.create_dataset(name, data=getattr(self, name))
            for group, values in (("events", self.events), ("diagnostics", self.diagnostics)):
                g = f.create_group(group)
                for name, value in values.items():
                    g.create_dataset(name, data=value)
            objects = f.create_group("objects")
            for obj in self.objects:
                g = objects.create_group(obj.name)
                for name in ("vertices", "faces", "color", "poses"):
                    g.create_dataset(name, data=getattr(obj, name))
            images = f.create_group("images")
            for camera, data in self.images.items():
                g = images.create_group(camera)
                g.create_dataset("steps", data=data.steps)
                g.create_dataset("rgb", data=data.rgb, compression="gzip", compression_opts=4)
                g.create_dataset("depth", data=data.depth, compression="gzip", compression_opts=4)
        tmp.replace(path)
        return path


KEY_FIELDS = {"method": str, "task": str, "disturbance": str, "seed": int}
"""the meta fields that index a recording, and their types"""
MISSING_KEY_FIELDS = {"method": "?", "task": "?", "disturbance": "?", "seed": -1}
"""what an absent key field reads as (one present with another type makes the file unreadable)"""


def read_meta(f: h5py.File, path: Path) -> dict:
    """The ``meta`` attribute of an open recording, checked: a JSON object whose key fields have their
    types; :class:`RecordingError` naming the file otherwise."""
    unsafe = hdf5_external_reference(f)
    if unsafe is not None:
        raise RecordingError(f"{path}: refused, {unsafe} (a recording must hold its own data)")
    schema = f.attrs.get("schema", -1)
    if not isinstance(schema, (int, np.integer)) or int(schema) not in READABLE_SCHEMAS:
        raise RecordingError(f"{path}: recording schema {schema}, this version reads {SCHEMA_VERSION}")
    if "meta" not in f.attrs:
        raise RecordingError(f"{path}: no meta attribute")
    try:
        meta = json.loads(f.attrs["meta"])
        if int(schema) == 1 and isinstance(meta, dict) and "trajectory_error" in meta:
            meta["path_deviation"] = meta.pop("trajectory_error")  # what schema 1 called the path deviation
    except (TypeError, ValueError) as error:
        raise RecordingError(f"{path}: meta is not JSON ({error})") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{path}: meta is a JSON {type(meta).__name__}, not an object")
    for name, kind in KEY_FIELDS.items():
        value = meta.setdefault(name, MISSING_KEY_FIELDS[name])
        if not isinstance(value, kind) or isinstance(value, bool):
            raise RecordingError(f"{path}: meta.{name} is {value!r}, not a {kind.__name__}")
    return meta


def _check_shapes(recording: Recording, path: Path) -> None:
    steps = len(recording)
    if recording.qpos.ndim != 2 or steps < 1:
        raise RecordingError(f"{path}: qpos has shape {recording.qpos.shape}; a recording has steps x joints, "
                             f"at least one step")
    expected = dict(tcp=(steps, 7), ft_wrench=(steps, 6), path_deviation=(steps,), success=(steps,))
    for name, shape in expected.items():
        if getattr(recording, name).shape != shape:
            raise RecordingError(f"{path}: {name} has shape {getattr(recording, name).shape}, expected {shape}")
    if recording.action.ndim != 2 or len(recording.action) != steps:
        raise RecordingError(f"{path}: action has shape {recording.action.shape}, expected ({steps}, A)")
    if recording.reference_path.ndim != 2 or recording.reference_path.shape[1:] != (3,):
        raise RecordingError(f"{path}: reference_path has shape {recording.reference_path.shape}, expected (P, 3)")
    if recording.robot_base.shape != (7,):
        raise RecordingError(f"{path}: robot_base has shape {recording.robot_base.shape}, expected (7,)")
    for name, flags in recording.events.items():
        if flags.shape != (steps,):
            raise RecordingError(f"{path}: events/{name} has shape {flags.shape}, expected ({steps},)")
    for name, values in recording.diagnostics.items():
        if values.ndim < 1 or len(values) != steps:
            raise RecordingError(f"{path}: diagnostics/{name} has shape {values.shape}, expected ({steps}, ...)")
    for obj in recording.objects:
        if obj.vertices.ndim != 2 or obj.vertices.shape[1:] != (3,) or obj.faces.ndim != 2 \
                or obj.faces.shape[1:] != (3,) or obj.color.shape != (4,) or obj.poses.shape != (steps, 7):
            raise RecordingError(f"{path}: objects/{obj.name} has arrays of the wrong shape")
        if len(obj.faces) and (obj.faces.min() < 0 or obj.faces.max() >= len(obj.vertices)):
            raise RecordingError(f"{path}: objects/{obj.name} has faces indexing missing vertices")
    for camera, images in recording.images.items():
        n = len(images.steps)
        if images.steps.ndim != 1 or images.rgb.ndim != 4 or images.rgb.shape[0] != n or images.rgb.shape[3] != 3 \
                or images.depth.shape != images.rgb.shape[:3] or images.rgb.dtype != np.uint8:
            raise RecordingError(f"{path}: images/{camera} has rgb {images.rgb.shape} {images.rgb.dtype}, depth "
                                 f"{images.depth.shape} and {n} steps; expected (N, H, W, 3) uint8 and (N, H, W)")


def _datasets(group, path: Path, name: str) -> dict[str, np.ndarray]:
    if not isinstance(group, h5py.Group):
        raise RecordingError(f"{path}: {name} is not a group")
    values = {}
    for key, item in group.items():
        if not isinstance(item, h5py.Dataset):
            raise RecordingError(f"{path}: {name}/{key} is not a dataset")
        values[key] = item[()]
    return values


def _groups(group, path: Path, name: str) -> dict[str, dict[str, np.ndarray]]:
    if not isinstance(group, h5py.Group):
        raise RecordingError(f"{path}: {name} is not a group")
    return {key: _datasets(item, path, f"{name}/{key}") for key, item in group.items()}


def load_recording(path: Path) -> Recording:
    """The recording in ``path``, every array's shape checked; :class:`RecordingError` naming the file
    when it is missing, unreadable, of another schema, malformed or not self-contained."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording")
    try:
        with h5py.File(path, "r") as f:
            meta = read_meta(f, path)

            def read(name):
                if not isinstance(f.get(name), h5py.Dataset):
                    raise RecordingError(f"{path}: no {name} dataset")
                return np.asarray(f[name][()])

            objects = _groups(f["objects"], path, "objects")
            images = _groups(f["images"], path, "images")
            recording = Recording(
                meta=meta, qpos=read("qpos"), tcp=read("tcp"), ft_wrench=read("ft_wrench"),
                action=read("action"), path_deviation=read("path_deviation" if "path_deviation" in f
                                                           else "trajectory_error"), success=read("success"),
                reference_path=read("reference_path"), robot_base=read("robot_base"),
                events=_datasets(f["events"], path, "events"),
                diagnostics=_datasets(f["diagnostics"], path, "diagnostics"),
                objects=[SceneObject(name, g["vertices"], g["faces"], g["color"], g["poses"])
                         for name, g in objects.items()],
                images={camera: CameraImages(g["steps"], g["rgb"], g["depth"]) for camera, g in images.items()})
    except RecordingError:
        raise
    except (OSError, KeyError, ValueError, TypeError, AttributeError) as error:
        raise RecordingError(f"{path}: not a readable episode recording ({type(error).__name__}: {error})") from None
    _check_shapes(recording, path)
    return recording


def measure_recordings(folders, measure: Callable[[Recording], dict], table: Callable[[list[dict]], str],
                       command: str, out: Optional[Path] = None) -> list[dict]:
    """``measure`` of every recording (*.h5) in ``folders`` (a recording that does not load is skipped with a
    line on stderr; FileNotFoundError where there is none), the markdown ``table`` of them printed and, with
    ``out``, written there under the ``command`` that made it: the analyses of recordings (``bvcf.closing``,
    ``bvcf.entry``)."""
    paths = sorted(path for folder in folders for path in Path(folder).glob("*.h5"))
    if not paths:
        raise FileNotFoundError(f"no recordings (*.h5) in {', '.join(map(str, folders))}")
    measured = []
    for path in paths:
        try:
            measured.append(measure(load_recording(path)))
        except RecordingError as error:
            print(f"skipped: {error}", file=sys.stderr)
    text = table(measured)
    print(text, end="")
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(f"Command: `{command}`\n\n{text}")
    return measured


def find_recordings(root: Path) -> list[Path]:
    """Every ``*.h5`` recording under ``root`` (any depth), sorted."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*.h5") if p.parent.name == "recordings")


def recording_name(method: str, task: str, disturbance: str, seed: int) -> str:
    return f"{method}__{task}__{disturbance}__seed{seed}.h5"


def _actor_mesh(actor) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(vertices, faces, rgba) of env 0's copy of a ManiSkill actor, from its render shapes."""
    import sapien
    from mani_skill.utils.geometry.trimesh_utils import get_render_shape_meshes, merge_meshes

    entity = actor._objs[0]
    body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
    if body is None:
        return None
    meshes, color = [], np.array([0.6, 0.6, 0.6, 1.0])
    for shape in body.render_shapes:
        meshes += get_render_shape_meshes(shape)
        material = getattr(shape, "material", None)
        if material is None and getattr(shape, "parts", None):
            material = shape.parts[0].material
        if material is not None:
            color = np.asarray(material.base_color, dtype=np.float64)
    mesh = merge_meshes(meshes)
    if mesh is None:
        return None
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32), color.astype(np.float32)


def _numpy(value) -> np.ndarray:
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


class EpisodeRecorder:
    """Builds the :class:`Recording` of env ``env_index`` of a :class:`bvcf.envs.ManiSkillTorchRLEnv`.

    Call :meth:`start` after the reset, :meth:`record` once per control step
    with the observation the policy saw, its output and the step's result,
    and :meth:`finish` at the end."""

    def __init__(self, env, meta: dict, env_index: int = 0, image_stride: int = 5):
        if image_stride < 1:
            raise ValueError(f"image_stride must be >= 1, got {image_stride}")
        self.env, self.meta, self.i, self.image_stride = env, dict(meta), env_index, image_stride
        self.rows: dict[str, list] = {}
        self.base = env.maniskill_env.unwrapped

    def _append(self, group: dict, name: str, value) -> None:
        group.setdefault(name, []).append(_numpy(value))

    def start(self) -> None:
        u = self.base
        self.rows = dict(state={}, events={}, diagnostics={}, poses={}, images={})
        self.image_steps: list[int] = []
        self.step = 0
        self.reference_path = _numpy(u.reference_path[self.i]).astype(np.float32)
        self.robot_base = _numpy(u.agent.robot.pose.raw_pose[self.i]).astype(np.float32)
        self.meshes = {}
        for name, actor in u.scene.actors.items():
            if name in SKIPPED_ACTORS:
                continue
            mesh = _actor_mesh(actor)
            if mesh is not None:
                self.meshes[name] = (actor, mesh)

    def record(self, obs: TensorDictBase, policy_out: Optional[TensorDictBase], action: torch.Tensor,
               success: torch.Tensor) -> None:
        u, i, rows = self.base, self.i, self.rows
        state = rows["state"]
        tcp = obs["tcp_pose"][i]
        self._append(state, "qpos", obs["qpos"][i])
        self._append(state, "tcp", tcp)
        self._append(state, "ft_wrench", obs["ft_wrench"][i])
        self._append(state, "action", action[i])
        self._append(state, "success", success.reshape(-1)[i])
        error = distance_to_polyline(tcp[None, :3].float(), torch.as_tensor(self.reference_path)[None])[0]
        self._append(state, "path_deviation", 1000.0 * error)
        for name in EVENTS:
            self._append(rows["events"], name, u.disturbances.events[name][i])
        if policy_out is not None:
            for name in DIAGNOSTICS:
                if name in policy_out.keys():
                    self._append(rows["diagnostics"], name, policy_out[name][i].float())
        for name, (actor, _) in self.meshes.items():
            self._append(rows["poses"], name, actor.pose.raw_pose[i])
        if self.step % self.image_stride == 0:
            self.image_steps.append(self.step)
            for camera, (rgb_key, depth_key) in CAMERAS.items():
                if rgb_key in obs.keys():
                    self._append(rows["images"], camera + "/rgb", obs[rgb_key][i])
                    self._append(rows["images"], camera + "/depth", obs[depth_key][i][..., 0].to(torch.int32))
        self.step += 1

    def finish(self, info: Optional[dict] = None) -> Recording:
        """The recording so far; ``info`` (the env's last evaluation) fills the episode's metrics."""
        u, i = self.base, self.i
        info = info if info is not None else u.get_info()
        stack = lambda rows, dtype=None: {k: np.stack(v).astype(dtype) if dtype else np.stack(v)  # noqa: E731
                                          for k, v in rows.items()}
        state = stack(self.rows["state"])
        if not state:
            raise ValueError("nothing recorded: call record() at least once")
        meta = dict(self.meta, steps=len(state["qpos"]), control_dt=float(u.control_timestep),
                    joint_names=[j.name for j in u.agent.robot.active_joints], image_stride=self.image_stride,
                    success=bool(state["success"].any()))
        for key in ("completion_time", "path_deviation", "peak_contact_force"):
            if key in info:
                meta[key] = float(_numpy(info[key]).reshape(-1)[i])
        images = {}
        for camera in CAMERAS:
            if camera + "/rgb" in self.rows["images"]:
                depth = np.stack(self.rows["images"][camera + "/depth"]).clip(0, 65535).astype(np.uint16)
                images[camera] = CameraImages(np.asarray(self.image_steps, np.int64),
                                              np.stack(self.rows["images"][camera + "/rgb"]).astype(np.uint8), depth)
        poses = stack(self.rows["poses"], np.float32)
        objects = [SceneObject(name, *mesh, poses=poses[name]) for name, (_, mesh) in self.meshes.items()]
        return Recording(meta=meta, qpos=state["qpos"].astype(np.float32), tcp=state["tcp"].astype(np.float32),
                         ft_wrench=state["ft_wrench"].astype(np.float32), action=state["action"].astype(np.float32),
                         path_deviation=state["path_deviation"].astype(np.float32),
                         success=state["success"].astype(bool), reference_path=self.reference_path,
                         robot_base=self.robot_base, events=stack(self.rows["events"], bool),
                         diagnostics=stack(self.rows["diagnostics"], np.float32), objects=objects, images=images)
