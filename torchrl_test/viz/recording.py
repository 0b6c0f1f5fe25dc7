"""One episode as a Rerun recording: what is logged, under which entity path, on which timeline.

:func:`log_episode` logs a flat ``[T]`` episode TensorDict in the dataset's keys (a dataset's
rows, or a rollout as :func:`~torchrl_test.viz.sources.policy_episode` returns it) into a
:class:`rerun.RecordingStream`; :func:`write_recording` writes it to an ``.rrd`` file (atomically)
with a default layout (:func:`episode_blueprint`) that Rerun's viewer opens with. Every entry is
found by name (:data:`~torchrl_test.envs.observations.PROPRIO`,
:data:`~torchrl_test.envs.observations.VISION`, the tactile channels of
:data:`~torchrl_test.envs.sensors.TACTILE_CHANNELS`), never by a copied index.

Timelines: ``step`` (the ``"timestep"`` entry; step ``t`` shows the observation before action
``t``, and one more step, ``T``, the observation the last action led to) and, when the episode's
simulated clock is known (a rollout), ``sim_time`` (seconds of simulated time). The entity paths
are :data:`ENTITY_PATHS`.

Examples:
    >>> import tempfile
    >>> import rerun as rr
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> episode = synthetic_trajectories(1, seed=0)
    >>> path = write_recording(tempfile.mkdtemp() + "/episode.rrd", episode)
    >>> paths = rr.chunk.RrdReader(path).store().schema().entity_paths()
    >>> "/tactile/left/depth" in paths, "/action/grip" in paths, "/skill" in paths
    (True, True, True)
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch
from tensordict import TensorDictBase

from torchrl_test._atomic import write_atomically
from torchrl_test.envs.furniture import FurnitureSpec, get_furniture
from torchrl_test.envs.observations import ACTION_DIM, PROPRIO, VISION
from torchrl_test.envs.safety import SafetyRule
from torchrl_test.envs.scene import leg_geometry
from torchrl_test.envs.sensors import TACTILE_CHANNELS
from torchrl_test.skills import SKILL_NAMES

__all__ = ["ACTION_NAMES", "APPLICATION_ID", "ENTITY_PATHS", "PAD_NAMES", "SKILL_COLORS", "episode_blueprint",
           "log_episode", "read_recording", "write_recording"]

#: The recording's application id (Rerun's viewer groups recordings by it).
APPLICATION_ID = "torchrl_test"
#: The tactile pads in the order of the observation's first axis.
PAD_NAMES = ("left", "right")
#: The action's entries: tool translation and rotation vector (of their bounds), gripper command.
ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz", "grip")
if len(ACTION_NAMES) != ACTION_DIM:
    raise ImportError(f"ACTION_NAMES names {len(ACTION_NAMES)} entries, the cell's action has {ACTION_DIM}")

#: Entity path -> what it holds. ``camera`` only with frames; ``world/leg`` and ``world/top`` only
#: with the privileged ``("state", ...)`` poses; ``return_to_go`` only where the episode has one.
ENTITY_PATHS: dict[str, str] = {
    "camera": "Image (JPEG): the cell's fixed camera, one frame per step",
    **{f"tactile/{pad}/{channel}": f"Tensor [rows, cols]: the {pad} pad's {channel} taxel image"
       for pad in PAD_NAMES for channel in TACTILE_CHANNELS},
    **{f"tactile/{pad}/force": f"Scalars: normal force on the {pad} pad (N, proprio pad_force)" for pad in PAD_NAMES},
    "world": "ViewCoordinates: right-handed, z up (metres, the cell's world frame)",
    "world/tool": "Transform3D + TransformAxes3D: the tool centre point (proprio tcp_pos, tcp_quat)",
    "world/tool_path": "LineStrips3D (static): the tool centre point's path over the episode",
    "world/hole_estimate": "Transform3D + TransformAxes3D + Points3D: the hole as the camera estimates it "
                           "(vision hole_pos, hole_quat; its z axis is the hole's axis)",
    "world/leg_tip_estimate": "Points3D: the tracked leg tip (vision hole_pos - tip_offset)",
    "world/leg": "Transform3D + Boxes3D: the leg's true pose (state leg_pose) and its bar",
    "world/top": "Transform3D + Boxes3D: the furniture top's true pose (state top_pose) and its plate",
    "skill": "StateChange: the skill being executed (a lane per skill in a state timeline view)",
    "events": "TextLog: skill switches (with the segment); safety halts and the assembly, at the state they "
              "are reached",
    **{f"action/{name}": f"Scalars: action entry {name} in the cell's [-1, 1] action space" for name in ACTION_NAMES},
    "reward": "Scalars: the step's reward (next, reward)",
    "return_to_go": "Scalars: return_to_go (a dataset's reward-to-go to the segment's end; a learned "
                    "policy's return conditioning)",
}

#: One colour per skill (matplotlib's first five), for the skill lanes and the figures alike.
SKILL_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189))


def _xyzw(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rerun's quaternion order (x, y, z, w) of the cell's (w, x, y, z)."""
    return np.asarray(quat_wxyz)[..., [1, 2, 3, 0]]


def _numpy(td: TensorDictBase, key) -> np.ndarray:
    return td.get(key).detach().cpu().numpy()


def _states(episode: TensorDictBase, key) -> np.ndarray | None:
    """``[T + 1, ...]``: entry ``key`` at each step and, when the episode holds it, after the last one."""
    if episode.get(key, None) is None:
        return None
    values = _numpy(episode, key)
    after = episode.get(("next", *((key,) if isinstance(key, str) else key)), None)
    if after is None:
        return values
    return np.concatenate([values, after[-1:].detach().cpu().numpy()])


def _value_ranges(tactile: np.ndarray) -> list[tuple[float, float]]:
    """One range per channel over the whole episode, so a colour means the same value at every step
    (signed channels symmetric around 0)."""
    ranges = []
    for c in range(tactile.shape[2]):
        low, high = float(tactile[:, :, c].min()), float(tactile[:, :, c].max())
        if low < 0.0:
            bound = max(-low, high, 1e-6)
            ranges.append((-bound, bound))
        else:
            ranges.append((0.0, max(high, 1e-6)))
    return ranges


def _log_static_geometry(rec: rr.RecordingStream, spec: FurnitureSpec | None, tcp: np.ndarray,
                         has_leg: bool, has_top: bool) -> None:
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/tool", rr.TransformAxes3D(0.05), static=True)
    rec.log("world/tool_path", rr.LineStrips3D([tcp], colors=[(160, 160, 160)], radii=0.001), static=True)
    rec.log("world/hole_estimate", rr.TransformAxes3D(0.03), static=True)
    rec.log("world/hole_estimate", rr.Points3D([[0.0, 0.0, 0.0]], radii=0.003, colors=[(255, 200, 0)],
                                               labels=["hole (vision)"]), static=True)
    rec.log("skill", rr.StateConfiguration(values=list(SKILL_NAMES), labels=list(SKILL_NAMES),
                                           colors=list(SKILL_COLORS)), static=True)
    if spec is None:
        return
    if has_leg:
        geo = leg_geometry(spec)
        pose = dict(centers=[geo["bar_pos"]], quaternions=[rr.Quaternion(xyzw=_xyzw(geo["bar_quat"]))],
                    colors=[tuple(int(255 * c) for c in spec.leg_rgba[:3])], labels=["leg"])
        if spec.leg_profile == "round":
            bar = rr.Cylinders3D(lengths=[spec.leg_length], radii=[spec.leg_width / 2], **pose)
        else:
            bar = rr.Boxes3D(half_sizes=[[spec.leg_width / 2, spec.leg_width / 2, spec.leg_length / 2]], **pose)
        rec.log("world/leg", bar, static=True)
    if has_top:
        sx, sy, t = spec.top_size
        rec.log("world/top", rr.Boxes3D(centers=[[0.0, 0.0, t / 2]], half_sizes=[[sx / 2, sy / 2, t / 2]],
                                        colors=[tuple(int(255 * c) for c in spec.top_rgba[:3])], labels=["top"]),
                static=True)


def log_episode(rec: rr.RecordingStream, episode: TensorDictBase, *, furniture: str | FurnitureSpec | None = None,
                sim_time: Sequence[float] | None = None, frames: Sequence[np.ndarray] | None = None,
                progress: bool = False) -> int:
    """Log one ``[T]`` episode into ``rec``; returns the number of steps logged on ``step`` (``T`` or ``T + 1``).

    ``episode`` holds, per step, ``("observation", "proprio" | "vision" | "tactile")``,
    ``"action"`` (the cell's action space), ``"skill"``, ``"timestep"`` and ``("next", "reward")``;
    used when present: ``("next", "observation", ...)`` (the final step ``T``), ``"segment"``,
    ``"return_to_go"``, ``("state", "leg_pose" | "top_pose")`` (drawn with ``furniture``'s
    geometry), ``("next", "success" | "safety")``. ``sim_time`` holds the simulated clock at each
    step (``T + 1`` values: before each action and after the last) and ``frames`` the camera's
    RGB ``[H, W, 3]`` frames at the same instants (``T`` or ``T + 1`` of them).
    """
    if episode.batch_dims != 1 or episode.shape[0] == 0:
        raise ValueError(f"log_episode expects one non-empty [T] episode, got batch size {tuple(episode.batch_size)}")
    for key in (("observation", "proprio"), ("observation", "vision"), ("observation", "tactile"), "action", "skill",
                "timestep", ("next", "reward")):
        if episode.get(key, None) is None:
            raise KeyError(f"log_episode: the episode has no entry {key!r}")
    n = episode.shape[0]
    proprio, vision = _states(episode, ("observation", "proprio")), _states(episode, ("observation", "vision"))
    tactile = _states(episode, ("observation", "tactile"))
    steps_logged = proprio.shape[0]
    for name, values in (("sim_time", sim_time), ("frames", frames)):
        if values is not None and len(values) not in (n, n + 1):
            raise ValueError(f"log_episode: {len(values)} {name} for an episode of {n} steps (expected {n} or {n + 1})")
    timestep = _numpy(episode, "timestep").reshape(n).astype(np.int64)
    steps = np.append(timestep, timestep[-1] + 1)
    spec = get_furniture(furniture) if furniture is not None else None
    leg, top = _states(episode, ("state", "leg_pose")), _states(episode, ("state", "top_pose"))
    tcp = PROPRIO.get(proprio, "tcp_pos")
    _log_static_geometry(rec, spec, tcp, leg is not None, top is not None)

    tcp_quat, pad_force = _xyzw(PROPRIO.get(proprio, "tcp_quat")), PROPRIO.get(proprio, "pad_force")
    hole, hole_quat = VISION.get(vision, "hole_pos"), _xyzw(VISION.get(vision, "hole_quat"))
    tip = hole - VISION.get(vision, "tip_offset")
    ranges = _value_ranges(tactile)
    action, skill = _numpy(episode, "action").reshape(n, -1), _numpy(episode, "skill").reshape(n).astype(np.int64)
    reward = _numpy(episode, ("next", "reward")).reshape(n)
    rtg = _numpy(episode, "return_to_go").reshape(n) if episode.get("return_to_go", None) is not None else None
    segment = _numpy(episode, "segment").reshape(n) if episode.get("segment", None) is not None else None
    success = (_numpy(episode, ("next", "success")).reshape(n) if episode.get(("next", "success"), None) is not None
               else np.zeros(n, dtype=bool))
    safety = (_numpy(episode, ("next", "safety")).reshape(n) if episode.get(("next", "safety"), None) is not None
              else np.zeros(n, dtype=np.int64))

    # The time series go as columns (one call each); the images, poses and events step by step.
    series = {f"tactile/{pad}/force": pad_force[:, p] for p, pad in enumerate(PAD_NAMES)}
    series.update({f"action/{name}": action[:, i] for i, name in enumerate(ACTION_NAMES)})
    series.update({"reward": reward, **({"return_to_go": rtg} if rtg is not None else {})})
    for entity, values in series.items():
        m = len(values)
        times = [rr.TimeColumn("step", sequence=steps[:m])]
        if sim_time is not None and len(sim_time) >= m:
            times.append(rr.TimeColumn("sim_time", duration=np.asarray(sim_time[:m], dtype=np.float64)))
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

    iterator = range(steps_logged)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="recording", unit="step", leave=False)
    for t in iterator:
        rec.set_time("step", sequence=int(steps[t]))
        if sim_time is not None and t < len(sim_time):
            rec.set_time("sim_time", duration=float(sim_time[t]))
        if frames is not None and t < len(frames):
            rec.log("camera", rr.Image(np.ascontiguousarray(frames[t])).compress(jpeg_quality=85))
        for p, pad in enumerate(PAD_NAMES):
            for c, channel in enumerate(TACTILE_CHANNELS):
                rec.log(f"tactile/{pad}/{channel}", rr.Tensor(tactile[t, p, c], dim_names=("row", "col"),
                                                                value_range=ranges[c]))
        rec.log("world/tool", rr.Transform3D(translation=tcp[t], quaternion=rr.Quaternion(xyzw=tcp_quat[t])))
        rec.log("world/hole_estimate", rr.Transform3D(translation=hole[t],
                                                      quaternion=rr.Quaternion(xyzw=hole_quat[t])))
        rec.log("world/leg_tip_estimate", rr.Points3D([tip[t]], radii=0.003, colors=[(0, 200, 255)],
                                                      labels=["leg tip (tracked)"]))
        for name, pose in (("world/leg", leg), ("world/top", top)):
            if pose is not None and t < len(pose):
                rec.log(name, rr.Transform3D(translation=pose[t, :3], quaternion=rr.Quaternion(xyzw=_xyzw(pose[t, 3:]))))
        if t > 0:  # what the previous action led to, at the state it reached
            if safety[t - 1]:
                rule = SafetyRule(int(safety[t - 1])).name.lower()
                rec.log("events", rr.TextLog(f"safety halt: {rule}", level="WARN"))
            if success[t - 1] and (t == 1 or not success[t - 2]):
                rec.log("events", rr.TextLog("assembled", level="INFO"))
        if t == n:  # the state the last action led to: no action, skill or reward
            continue
        if t == 0 or skill[t] != skill[t - 1] or (segment is not None and segment[t] != segment[t - 1]):
            name = SKILL_NAMES[skill[t]]
            rec.log("skill", rr.StateChange(state=name))
            where = f" (segment {int(segment[t])})" if segment is not None else ""
            rec.log("events", rr.TextLog(f"skill {name}{where}", level="INFO"))
    return steps_logged


def episode_blueprint(*, camera: bool = False) -> rrb.Blueprint:
    """The viewer's default layout: the 3D scene (and the camera), the tactile images, the time series."""
    scene = [rrb.Spatial3DView(origin="world", name="tool, hole estimate, parts")]
    if camera:
        scene.append(rrb.Spatial2DView(origin="camera", name="camera"))
    tactile = [rrb.TensorView(origin=f"tactile/{pad}/{channel}", name=f"{pad} {channel}")
               for pad in PAD_NAMES for channel in TACTILE_CHANNELS]
    series = [
        rrb.StateTimelineView(origin="skill", name="skill"),
        rrb.TimeSeriesView(origin="action", name="action"),
        rrb.TimeSeriesView(contents=["reward", "return_to_go"], name="reward, return-to-go"),
        rrb.TimeSeriesView(contents=[f"tactile/{pad}/force" for pad in PAD_NAMES], name="pad force (N)"),
        rrb.TextLogView(origin="events", name="events"),
    ]
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*scene), rrb.Grid(*tactile, grid_columns=2), rrb.Vertical(*series)),
                         collapse_panels=True)


def write_recording(path: str | os.PathLike, episode: TensorDictBase, *, furniture: str | FurnitureSpec | None = None,
                    sim_time: Sequence[float] | None = None, frames: Sequence[np.ndarray] | None = None,
                    name: str | None = None, properties: Mapping[str, object] | None = None,
                    progress: bool = False) -> Path:
    """Write ``episode`` (see :func:`log_episode`) as the Rerun recording ``path`` (``.rrd``) and return it.

    The file is written atomically (a reader never sees a partial recording) and replaces any
    file at ``path``. ``name`` is the recording's name in the viewer; ``properties`` (e.g. the
    source and the episode's metrics) are stored as the recording's ``episode`` property.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=name or path.stem)
        rec.set_log_time_enabled(False)  # the timelines are the episode's own
        rec.save(tmp, default_blueprint=episode_blueprint(camera=frames is not None and len(frames) > 0))
        strict = rr.strict_mode()
        rr.set_strict_mode(True)  # data Rerun cannot log raises, not a warning beside a partial file
        try:
            if name is not None:
                rec.send_recording_name(name)
            if properties:
                rec.send_property("episode", rr.AnyValues(**{k: _property(v) for k, v in properties.items()}))
            log_episode(rec, episode, furniture=furniture, sim_time=sim_time, frames=frames, progress=progress)
            rec.flush()
        finally:
            rr.set_strict_mode(strict)
            rec.disconnect()

    write_atomically(path, write)
    return path


def _property(value):
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (bool, int, float, str)):
        return [value]
    return [str(value)]


def read_recording(path: str | os.PathLike, timeline: str = "step") -> dict[str, dict[str, list]]:
    """The temporal rows of the recording ``path``, per entity path (without the leading ``/``):
    ``{"step": [...], <component column>: [...], ...}`` in ``timeline`` order, each component's
    values as :mod:`pyarrow` reads them (a list of instances per row). Static rows and Rerun's own
    entities (``__...``) are left out.

    Examples:
        >>> import tempfile
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> path = write_recording(tempfile.mkdtemp() + "/episode.rrd", synthetic_trajectories(1, seed=0))
        >>> rows = read_recording(path)
        >>> rows["reward"]["step"][:3], len(rows["reward"]["Scalars:scalars"])
        ([0, 1, 2], 26)
    """
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in rr.chunk.RrdReader(path).store().stream().to_chunks():
        entity = chunk.entity_path.lstrip("/")
        if chunk.is_static or entity.startswith("__") or timeline not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        for column in batch.schema.names:
            if not column.startswith("rerun."):
                rows[entity][column] += batch.column(column).to_pylist()
    out = {}
    for entity, columns in rows.items():
        order = np.argsort(columns[timeline], kind="stable")
        out[entity] = {k: [v[i] for i in order] for k, v in columns.items()}
    return out
