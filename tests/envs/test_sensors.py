"""Multi-rate sensing: tactile at 30 Hz, vision at 15 Hz with latency and noise, occlusion by line of sight."""

import numpy as np
import pytest

from torchrl_test.envs.cell import AssemblyCell, CellConfig


def run_for(cell, seconds):
    """Hold the tool still for ``seconds`` of simulated time, in one controlled move."""
    ticks = int(round(seconds / cell.config.control_dt))
    cell.move(cell.tcp_pos, cell.tcp_quat, -1.0, max_ticks=ticks)


def test_tactile_and_vision_rates():
    cell = AssemblyCell("square_table", config=CellConfig(reach_tolerance=0.0))  # never "reached": runs all ticks
    cell.reset(np.random.default_rng(0))
    start_time, vision0 = cell.data.time, cell.camera.frames_published
    run_for(cell, 2.0)
    elapsed = cell.data.time - start_time
    assert cell.tactile_frames / elapsed == pytest.approx(30.0, abs=1.0)
    assert (cell.camera.frames_published - vision0) / elapsed == pytest.approx(15.0, abs=1.0)


@pytest.mark.parametrize("latency", [0.0, 0.05, 0.12])
def test_vision_latency(latency):
    cell = AssemblyCell("square_table", config=CellConfig(vision_latency=latency, reach_tolerance=0.0))
    cell.reset(np.random.default_rng(0))
    ages = []
    for _ in range(30):
        cell.move(cell.tcp_pos, cell.tcp_quat, -1.0, max_ticks=3)
        ages.append(cell.data.time - cell.camera.frame_time)
    assert min(ages) >= latency - 1e-6
    assert max(ages) <= latency + 1 / 15 + cell.config.control_dt + 1e-6


def test_vision_noise_matches_configured_std():
    std = 0.005
    cell = AssemblyCell("square_table", config=CellConfig(vision_noise=std, reach_tolerance=0.0))
    cell.reset(np.random.default_rng(1))
    errors = []
    for _ in range(150):
        cell.move(cell.tcp_pos, cell.tcp_quat, -1.0, max_ticks=7)  # at least one new frame each time
        errors.append(cell.camera.estimate[1, :3] - cell.body_pose(cell.top_body)[:3])
    measured = np.asarray(errors).std(axis=0)
    assert measured == pytest.approx(np.full(3, std), rel=0.2)


def test_out_of_range_noise_is_rejected():
    with pytest.raises(ValueError, match="noise_std"):
        AssemblyCell("square_table", config=CellConfig(vision_noise=0.5))
    with pytest.raises(ValueError, match="CellConfig.vision_noise"):  # checked before the scene is built
        AssemblyCell("square_table", config=CellConfig(vision_noise=float("nan")))


def test_occlusion_follows_the_line_of_sight():
    cell = AssemblyCell("square_table")
    cell.reset(np.random.default_rng(0))
    end_tag = cell.camera.tag_sites[0][0]
    assert cell.camera.tag_visible(cell.data, end_tag)  # the tag on the leg's far end
    # Put the palm (5.45 cm above the tool centre point, which lies between open fingers) between
    # the camera and that tag.
    tag = cell.data.site_xpos[end_tag]
    between = tag + 0.25 * (cell.camera.camera_pos - tag)
    cell.move(between - [0, 0, 0.0545], cell.tcp_quat, -1.0)
    assert not cell.camera.tag_visible(cell.data, end_tag)


def test_tags_facing_away_are_not_seen():
    """The camera looks along -x at the upright leg: of the side tags it sees the +x face's only."""
    cell = AssemblyCell("square_table")
    cell.reset(np.random.default_rng(0), leg_yaw=0.0)
    sides = cell.camera.tag_sites[0][1:]  # on the bar's +x, -x, +y, -y faces
    assert [cell.camera.tag_visible(cell.data, s) for s in sides] == [True, False, False, False]


@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_held_leg_tracker_follows_the_leg_the_camera_loses(furniture):
    """Vision's tracked-leg entries (tip in the hole frame, the tip's world-frame offset to the
    hole and the turn onto its axis) stay on the true leg through a whole heuristic assembly,
    grasps and releases included, where the raw estimate falls a centimetre and more behind
    (50 ms of latency, and no frame while the gripper hides every tag)."""
    from torchrl_test.data.heuristics import HeuristicPolicy
    from torchrl_test.envs import FurnitureEnv
    from torchrl_test.envs.furniture import get_furniture
    from torchrl_test.envs.geometry import quat_conj, quat_rotate
    from torchrl_test.envs.observations import PROPRIO, VISION
    from torchrl_test.envs.scene import hole_pose_world

    spec = get_furniture(furniture)
    rollout = FurnitureEnv(furniture, seed=0).rollout(300, HeuristicPolicy(furniture, seed=0), break_when_any_done=True)
    assert bool(rollout["next", "success"][-1])
    tracked, raw = [], []
    for t in range(rollout.shape[0]):
        vision = rollout["observation", "vision"][t].double().numpy()
        hole_pos, hole_quat = hole_pose_world(spec, rollout["state", "top_pose"][t].double().numpy())
        to_hole = quat_conj(hole_quat)
        true_tip = quat_rotate(to_hole, rollout["state", "leg_pose"][t].double().numpy()[:3] - hole_pos)
        tracked.append(np.linalg.norm(VISION.get(vision, "tip_in_hole") - true_tip))
        proprio = rollout["observation", "proprio"][t].double().numpy()
        raw_leg = VISION.get(vision, "leg_from_tool") + PROPRIO.get(proprio, "tcp_pos")
        raw.append(np.linalg.norm(quat_rotate(to_hole, raw_leg - hole_pos) - true_tip))
    assert max(tracked) < 0.002
    assert max(raw) > 0.01
    assert VISION.get(vision, "axis_turn") == pytest.approx([0.0, 0.0, 0.0], abs=0.02)  # assembled: no turn left
    world_offset = quat_rotate(hole_quat, -VISION.get(vision, "tip_in_hole"))
    assert VISION.get(vision, "tip_offset") == pytest.approx(world_offset, abs=1e-6)


def test_held_part_tracker_needs_a_reference_site():
    from torchrl_test.envs.sensors import HeldPartTracker, PoseCamera

    cell = AssemblyCell("square_table")
    camera = PoseCamera(cell.model, [0.0, 0.0, 1.0], {"leg": (cell.names.leg, cell.names.leg_tag)})
    with pytest.raises(ValueError, match="reference_site"):
        HeldPartTracker(camera)
    with pytest.raises(ValueError, match="'nowhere' is not a site"):
        PoseCamera(cell.model, [0.0, 0.0, 1.0], {"leg": (cell.names.leg, cell.names.leg_tag)}, reference_site="nowhere")
    with pytest.raises(ValueError, match="'leg': tag sites"):
        PoseCamera(cell.model, [0.0, 0.0, 1.0], {"leg": (cell.names.leg, [cell.names.leg_tag, "no_tag"])})
    with pytest.raises(ValueError, match="held_gain"):
        HeldPartTracker(cell.camera, held_gain=0.0)


def test_held_leg_tracker_follows_a_leg_turned_in_the_grip():
    """A leg turned in the grip shows the camera a side tag below the pads; the tracker's
    in-tool pose follows it within a few frames."""
    import mujoco
    from torchrl.envs.utils import step_mdp

    from torchrl_test.data.heuristics import HeuristicPolicy
    from torchrl_test.envs import FurnitureEnv
    from torchrl_test.envs.geometry import axis_angle_quat, quat_mul, quat_rotate

    env, policy = FurnitureEnv("square_table", seed=0), HeuristicPolicy("square_table", seed=0)
    cell = env.task.cell
    td = env.reset()
    while not (cell.leg_tracker.holding and cell.gripper_width < 0.031):
        td = step_mdp(env.step(policy(td)))
    # Turn the leg 12 degrees about the closing axis, around the tool centre point, as a slip would.
    turn = axis_angle_quat(np.radians(12.0) * quat_rotate(cell.tcp_quat, [0.0, 1.0, 0.0]))
    qadr, tcp = cell.leg_qadr, cell.tcp_pos
    cell.data.qpos[qadr : qadr + 3] = tcp + quat_rotate(turn, cell.data.qpos[qadr : qadr + 3] - tcp)
    cell.data.qpos[qadr + 3 : qadr + 7] = quat_mul(turn, cell.data.qpos[qadr + 3 : qadr + 7])
    mujoco.mj_forward(cell.model, cell.data)

    def tip_error():
        tracked, _ = cell.leg_tracker.pose(cell.tcp_pos, cell.tcp_quat)
        return float(np.linalg.norm(tracked - cell.body_pose(cell.leg_body)[:3]))

    assert tip_error() > 0.008
    start = cell.data.time
    while cell.data.time < start + 0.6:  # about nine frames; each hold returns once settled
        cell.move(cell.tcp_pos, cell.tcp_quat, 1.0)
    assert cell.leg_tracker.holding
    assert tip_error() < 0.001


@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_vision_gives_the_turn_that_puts_the_leg_on_the_hole_axis(furniture):
    """The axis-turn entries, applied to the leg's axis, give the hole's: the stool's tilted holes
    ask for their 8 degrees (and the legs' 6 of slant), the square table's upright ones for none.
    The leg's raw estimate enters relative to the tool."""
    from torchrl_test.envs.geometry import angle_between, axis_angle_quat, quat_rotate
    from torchrl_test.envs.observations import PROPRIO, VISION
    from torchrl_test.envs.task import OneLegAssembly

    task = OneLegAssembly(furniture)
    task.reset(np.random.default_rng(3))
    task.cell.move(task.cell.tcp_pos, task.cell.tcp_quat, -1.0)  # a few camera frames
    obs = task.observation()
    turn = VISION.get(obs["vision"], "axis_turn").astype(np.float64)
    leg_axis, hole_axis = task.cell.leg_axis(), task.hole_axis()
    assert np.linalg.norm(turn) == pytest.approx(angle_between(leg_axis, hole_axis), abs=np.radians(0.5))
    assert angle_between(quat_rotate(axis_angle_quat(turn), leg_axis), hole_axis) < np.radians(0.5)
    if furniture == "stool":
        assert 5.0 < np.degrees(np.linalg.norm(turn)) < 15.0
    else:
        assert np.degrees(np.linalg.norm(turn)) < 1.0
    leg_from_tool = VISION.get(obs["vision"], "leg_from_tool") + PROPRIO.get(obs["proprio"], "tcp_pos")
    assert leg_from_tool == pytest.approx(task.cell.data.xpos[task.cell.leg_body], abs=0.003)
