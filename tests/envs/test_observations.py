"""The named fields of the vector observations: the env's specs, the task's vectors and the
frame change all follow :mod:`torchrl_test.envs.observations`."""

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.geometry import quat_conj, quat_rotate
from torchrl_test.envs.observations import (
    ACTION_DIM,
    LAYOUTS,
    PROPRIO,
    PROPRIO_DIM,
    VISION,
    VISION_DIM,
    ObservationField,
    ObservationLayout,
    field,
)
from torchrl_test.envs.scene import hole_pose_world
from torchrl_test.skills import Skill


@pytest.mark.parametrize("embodiment", ["floating", "jaco"])
@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_the_env_specs_take_their_sizes_from_the_layouts(furniture, embodiment):
    env = FurnitureEnv(furniture, embodiment, seed=0)
    spec = env.observation_spec["observation"]
    assert spec["proprio"].shape == (PROPRIO.dim,) == (PROPRIO_DIM,)
    assert spec["vision"].shape == (VISION.dim,) == (VISION_DIM,)
    assert env.full_action_spec["action"].shape == (ACTION_DIM,)
    td = env.reset()
    assert td["observation", "proprio"].shape == (PROPRIO_DIM,) and td["observation", "vision"].shape == (VISION_DIM,)
    assert set(LAYOUTS) == {"proprio", "vision"} and set(LAYOUTS) < set(spec.keys())
    env.close()


def test_the_layouts_are_contiguous_and_every_field_has_its_kind():
    for layout in (PROPRIO, VISION):
        start = 0
        for f in layout.fields:
            assert layout.slice(f.name) == slice(start, start + f.size)
            assert field(f.name) == (layout.modality, layout.slice(f.name))
            start += f.size
        assert start == layout.dim
    assert (PROPRIO_DIM, VISION_DIM) == (17, 28)  # the dataset's schema
    # the fields a change of frame turns: world-frame vectors and orientations, by name
    assert [f.name for f in PROPRIO.of_kind("vector")] == ["tcp_pos", "tcp_lin_vel", "tcp_ang_vel"]
    assert [f.name for f in VISION.of_kind("vector")] == ["leg_from_tool", "hole_pos", "hole_from_tool", "axis_turn",
                                                           "tip_offset"]
    assert [f.name for f in PROPRIO.of_kind("quat")] == ["tcp_quat"]
    assert [f.name for f in VISION.of_kind("quat")] == ["leg_quat", "hole_quat"]
    assert [f.name for f in VISION.of_kind("local")] == ["visible", "tip_in_hole"]
    with pytest.raises(KeyError, match="no field 'tip'"):
        VISION.slice("tip")
    with pytest.raises(KeyError, match="unknown observation field 'tip'"):
        field("tip")


def test_a_layout_refuses_bad_fields():
    with pytest.raises(ValueError, match="'pos'.*3 entries"):
        ObservationField("pos", 2, "vector")
    with pytest.raises(ValueError, match="'q'.*4 entries"):
        ObservationField("q", 3, "quat")
    with pytest.raises(ValueError, match="'w'.*kind"):
        ObservationField("w", 1, "scalar")
    with pytest.raises(ValueError, match="repeat"):
        ObservationLayout("x", [ObservationField("a", 1, "local"), ObservationField("a", 2, "local")])


def _parts(seed=0):
    g = np.random.default_rng(seed)
    return {f.name: g.standard_normal(f.size) for f in VISION.fields}


def test_pack_puts_every_named_part_where_its_slice_says():
    parts = _parts()
    x = VISION.pack(parts)
    assert x.shape == (VISION_DIM,) and x.dtype == np.float32
    for name, value in parts.items():
        np.testing.assert_allclose(VISION.get(x, name), value, rtol=1e-6)
    # get is a view over any leading dims, numpy or torch
    t = torch.as_tensor(np.stack([x, 2 * x]))
    torch.testing.assert_close(VISION.get(t, "tip_offset")[1], 2 * torch.as_tensor(x[25:28]))


def test_pack_refuses_a_missing_an_extra_or_a_wrong_size_field():
    parts = _parts()
    missing = {k: v for k, v in parts.items() if k != "tip_offset"}
    with pytest.raises(KeyError, match=r"missing fields \['tip_offset'\]"):
        VISION.pack(missing)
    with pytest.raises(KeyError, match=r"unknown fields \['tip_offst'\]"):
        VISION.pack({**parts, "tip_offst": np.zeros(3)})
    with pytest.raises(ValueError, match=r"vision\.hole_quat must have 4 entries, got shape \(3,\)"):
        VISION.pack({**parts, "hole_quat": np.zeros(3)})
    with pytest.raises(ValueError, match=r"proprio\.gripper_width must have 1 entries"):
        PROPRIO.pack({**{f.name: np.zeros(f.size) for f in PROPRIO.fields}, "gripper_width": np.zeros(2)})
    PROPRIO.pack({**{f.name: np.zeros(f.size) for f in PROPRIO.fields}, "gripper_width": 0.03})  # a scalar is 1 entry


@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_the_task_observation_is_its_named_parts(furniture):
    """Mid-reach on a heuristic rollout (leg held, tool moving; the stool's holes tilted), each
    named field of the env's observation is the quantity it names, computed from the cell."""
    env = FurnitureEnv(furniture, seed=0)
    policy = HeuristicPolicy(furniture, seed=0)
    cell = env.task.cell
    td = env.reset()
    checked, speeds = 0, []
    while checked < 5 and int(td["timestep"]) < 200:
        td = env.step(policy(td))
        if int(td["skill"]) != int(Skill.REACH):
            td = step_mdp(td)
            continue
        obs = td["next", "observation"]
        proprio, vision = obs["proprio"].double().numpy(), obs["vision"].double().numpy()
        tcp_pos, tcp_quat = cell.tcp_pos, cell.tcp_quat
        np.testing.assert_allclose(PROPRIO.get(proprio, "tcp_pos"), tcp_pos, atol=1e-6)
        np.testing.assert_allclose(PROPRIO.get(proprio, "tcp_quat"), tcp_quat, atol=1e-6)
        vel = np.zeros(6)  # mujoco's [angular, linear] velocity of the tool centre point
        mujoco.mj_objectVelocity(cell.model, cell.data, mujoco.mjtObj.mjOBJ_SITE, cell.tcp_site, vel, 0)
        np.testing.assert_allclose(PROPRIO.get(proprio, "tcp_lin_vel"), vel[3:], atol=1e-5)
        np.testing.assert_allclose(PROPRIO.get(proprio, "tcp_ang_vel"), vel[:3], atol=1e-5)
        speeds.append(np.linalg.norm(vel[3:]))
        np.testing.assert_allclose(PROPRIO.get(proprio, "gripper_width"), [cell.gripper_width], atol=1e-6)
        np.testing.assert_allclose(PROPRIO.get(proprio, "pad_force"), cell.pad_force, atol=1e-4)
        np.testing.assert_allclose(PROPRIO.get(proprio, "wrist_twist"), [cell.wrist_twist], atol=1e-6)
        # vision: the hole from the top's estimated pose, the tip as tracked in the grip
        hole_pos, hole_quat = hole_pose_world(env.task.spec, cell.camera.estimate[1])
        tip, leg_quat = cell.leg_tracker.pose(tcp_pos, tcp_quat)
        assert cell.leg_tracker.holding
        np.testing.assert_allclose(VISION.get(vision, "hole_pos"), hole_pos, atol=1e-6)
        np.testing.assert_allclose(VISION.get(vision, "hole_quat"), hole_quat, atol=1e-6)
        np.testing.assert_allclose(VISION.get(vision, "tip_offset"), hole_pos - tip, atol=1e-6)
        np.testing.assert_allclose(VISION.get(vision, "hole_from_tool"), hole_pos - tcp_pos, atol=1e-6)
        np.testing.assert_allclose(VISION.get(vision, "tip_in_hole"), quat_rotate(quat_conj(hole_quat), tip - hole_pos),
                                   atol=1e-6)
        np.testing.assert_allclose(VISION.get(vision, "leg_from_tool"), cell.camera.estimate[0][:3] - tcp_pos, atol=1e-6)
        np.testing.assert_allclose(VISION.get(vision, "leg_quat"), cell.camera.estimate[0][3:], atol=1e-6)
        np.testing.assert_allclose(VISION.get(vision, "visible"), cell.camera.visible.astype(float))
        # the turn carries the tracked leg's axis onto the hole's
        turn = VISION.get(vision, "axis_turn")
        angle = np.linalg.norm(turn)
        axis = turn / max(angle, 1e-12)
        leg_axis = quat_rotate(leg_quat, [0.0, 0.0, 1.0])
        turned = (leg_axis * np.cos(angle) + np.cross(axis, leg_axis) * np.sin(angle)
                  + axis * np.dot(axis, leg_axis) * (1 - np.cos(angle)))
        np.testing.assert_allclose(turned, quat_rotate(hole_quat, [0.0, 0.0, 1.0]), atol=1e-5)
        checked += 1
        td = step_mdp(td)
    assert checked >= 5
    assert max(speeds) > 1e-2  # the tool moves: swapped velocities would show
    env.close()
