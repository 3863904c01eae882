"""Granular fills (roboseek_ms/tasks/granular.py) and the pure predicates over them
(roboseek_ms/tasks/predicates.py): the predicates on scripted points, the fill's build (sphere
shapes, the small contact offset on the particles only, the merged view, the state dict), and a
fill that stays inside an upright cup through a shake."""

import math

import numpy as np
import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.tasks.granular import CONTACT_OFFSET, GranularFill, GranularSpec
from roboseek_ms.tasks.predicates import fraction, points_in_box, points_in_cylinder, spilled, tilt, upright
from roboseek_ms.tasks.reach import ReachEnv
from roboseek_ms.tasks.world import library_packages
from roboseek_ms.utils.geometry import axis_angle_to_quat

IDENTITY = torch.tensor([[1.0, 0.0, 0.0, 0.0]])


def test_points_in_a_turned_and_moved_cylinder():
    pos = torch.tensor([[1.0, 2.0, 0.5]])
    q = axis_angle_to_quat(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([math.pi / 2]))  # its z along world -y
    pts = torch.tensor([[[1.0, 2.0, 0.5], [1.0, 1.9, 0.5], [1.0, 2.1, 0.5], [1.0, 1.9, 0.58], [1.0, 1.9, 0.62]]])
    inside = points_in_cylinder(pts, pos, q, 0.1, 0.0, 0.2)
    # the axis point itself is on the bottom face (z = 0: out), 10 cm along -y is inside, +y is
    # below the bottom, 8 cm off the axis inside, 12 cm off out
    assert inside.tolist() == [[False, True, False, True, False]]
    assert points_in_cylinder(pts, pos, q, torch.tensor([0.13]), -0.2, 0.2).tolist() == [[True] * 5]


def test_fraction_and_spilled_on_scripted_fills_poured_0_and_100_percent():
    """Two envs, 4 droplets each: env 0 all in the cup (poured 0 %), env 1 all in the bowl (100 %);
    a droplet on the table outside both is spilled."""
    cup = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    bowl = torch.tensor([[0.3, 0.0, 0.0], [0.3, 0.0, 0.0]])
    q = IDENTITY.expand(2, 4)
    in_cup_pts = torch.tensor([[0.0, 0.0, 0.01], [0.01, 0.0, 0.02], [0.0, -0.01, 0.03], [-0.01, 0.01, 0.04]])
    pts = torch.stack([in_cup_pts, in_cup_pts + torch.tensor([0.3, 0.0, 0.0])])
    in_cup = points_in_cylinder(pts, cup, q, 0.03, 0.0, 0.09)
    in_bowl = points_in_cylinder(pts, bowl, q, 0.07, 0.0, 0.06)
    assert fraction(in_bowl).tolist() == [0.0, 1.0] and fraction(in_cup).tolist() == [1.0, 0.0]
    assert fraction(spilled(in_cup, in_bowl)).tolist() == [0.0, 0.0]
    pts[1, 0] = torch.tensor([0.6, 0.2, 0.004])  # one of env 1's on the table, away from both
    in_cup = points_in_cylinder(pts, cup, q, 0.03, 0.0, 0.09)
    in_bowl = points_in_cylinder(pts, bowl, q, 0.07, 0.0, 0.06)
    assert fraction(in_bowl).tolist() == [0.0, 0.75] and fraction(spilled(in_cup, in_bowl)).tolist() == [0.0, 0.25]
    assert fraction(torch.zeros(3, 0, dtype=torch.bool)).tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="at least one container"):
        spilled()


def test_points_in_box_and_upright():
    pts = torch.tensor([[[0.05, 0.0, 0.05], [0.2, 0.0, 0.05]]])
    assert points_in_box(pts, torch.zeros(1, 3), IDENTITY, [-0.1, -0.1, 0.0], [0.1, 0.1, 0.1]).tolist() == [[True, False]]
    q = axis_angle_to_quat(torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]), torch.tensor([0.4, 0.6]))
    torch.testing.assert_close(tilt(q), torch.tensor([0.4, 0.6]))
    assert upright(q, 0.5).tolist() == [True, False]


def test_a_bad_granular_spec_is_refused_by_field():
    with pytest.raises(ValueError, match="'radius' out of range, got -0.004"):
        GranularSpec("milk", 10, -0.004, 1e-4)
    with pytest.raises(ValueError, match="'friction'"):
        GranularSpec("milk", 10, 0.004, 1e-4, friction=(0.2, -1.0))
    with pytest.raises(ValueError, match="'max_depenetration_velocity' must be > 0 m/s or None, got 0.0"):
        GranularSpec("cereal", 10, 0.004, 1e-4, max_depenetration_velocity=0.0)


class ShakeEnv(ReachEnv):
    """Reach's tabletop with the library cup, kinematic, and a fill of spheres laid out in it; the
    cup follows ``shake`` (a pose per physics step) when set."""

    spec = GranularSpec("drops", 60, 0.004, 2.68e-4, friction=(0.2, 0.15), angular_damping=2.0)

    def _load_scene(self, options):
        super()._load_scene(options)
        from roboseek_ms.reconstruct.package import read_package
        from roboseek_ms.tasks.assets import build_asset

        path = library_packages(("cup",))["cup"]
        self.cup_pkg = read_package(path)
        self.cup = build_asset(self.scene, path, name="cup", initial_pose=sapien.Pose([0.5, 0.0, 0.0]),
                               body_type="kinematic")
        self.fill = GranularFill(self.scene, self.spec)
        self.t = 0.0
        self.shake = None

    def _initialize_episode(self, env_idx, options):
        super()._initialize_episode(env_idx, options)
        r = math.hypot(*self.cup_pkg["keypoints"]["rim"]["position"][:2])
        self.fill.set_positions(self.fill.layout((0.5, 0.0), r - 0.004, 0.006, seed=1)[None])
        self.t = 0.0

    def _before_simulation_step(self):
        self.t += 1.0 / self.sim_freq
        if self.shake is not None:
            self.cup._bodies[0].set_kinematic_target(self.shake(self.t))


def test_the_fill_is_built_as_spheres_with_a_small_contact_offset_and_is_in_the_state():
    env = ShakeEnv(robot_uids="kinova_gen3", obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")
    try:
        env.reset(seed=0)
        fill = env.fill
        shapes = [s for a in fill.particles for s in a._bodies[0].collision_shapes]
        assert len(shapes) == 60 and all(isinstance(s, sapien.physx.PhysxCollisionShapeSphere) for s in shapes)
        assert all(s.get_contact_offset() == pytest.approx(CONTACT_OFFSET) for s in shapes)
        cup_shapes = env.cup._bodies[0].collision_shapes
        assert all(s.get_contact_offset() == pytest.approx(0.02) for s in cup_shapes), "the scene keeps 0.02"
        p = fill.positions()
        assert p.shape == (1, 60, 3)
        names = set(env.get_state_dict()["actors"])
        assert {f"drops_{i}" for i in range(60)} <= names
        with pytest.raises(ValueError, match=r"must be \[b, 60, 3\]"):
            fill.set_positions(torch.zeros(1, 59, 3))
    finally:
        env.close()


def test_the_fill_stays_inside_the_upright_cup_through_a_shake():
    """Settle 0.5 s, then shake the cup +-3 cm along x at 2 Hz for 1 s (0.38 m/s, 4.7 m/s2 at peak,
    the notes' shake, tasks.md 3.2), then 0.5 s still: every sphere is inside the cup, none
    tunnelled through its wall or floor."""
    env = ShakeEnv(robot_uids="kinova_gen3", obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")
    try:
        env.reset(seed=0)
        zero = torch.zeros(env.action_space.shape)
        for _ in range(10):
            env.step(zero)

        def shake(t):
            x = 0.03 * math.sin(2 * math.pi * 2.0 * (t - 0.5)) if 0.5 <= t <= 1.5 else 0.0
            return sapien.Pose([0.5 + x, 0.0, 0.0])

        env.shake = shake
        moved = 0.0
        for _ in range(30):
            env.step(zero)
            moved = max(moved, abs(float(env.cup.pose.p[0, 0]) - 0.5))
        assert moved > 0.025, "the cup did shake"
        pkg = env.cup_pkg
        r = math.hypot(*pkg["keypoints"]["rim"]["position"][:2])
        h = pkg["keypoints"]["rim"]["position"][2]
        cup = env.cup.pose
        inside = points_in_cylinder(env.fill.positions(), cup.p, cup.q, r - 0.004 + 1e-3, 0.0, h)
        assert bool(inside.all()), np.round(env.fill.positions()[0][~inside[0]].numpy(), 3).tolist()
    finally:
        env.close()
