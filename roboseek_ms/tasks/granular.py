"""Poured or scooped material as rigid spheres: :class:`GranularFill` (tasks.md, 3.4).

ManiSkill 3 has no particle system; rigid spheres with containment counting are the common
substitute (RLBench's liquid balls, LTAMP's beads). The notes' measurements (tasks.md, 3.2, 3.3)
fix how they are built:

- primitive sphere collision shapes, one actor each, one merged view (``actor``);
- the scene's contact offset left at ManiSkill's 0.02 m, and ``CONTACT_OFFSET`` (2 mm) on the
  particle shapes only: about 17 times cheaper than the default at 400 spheres, and with the
  robot, table and containers at 0.02 no sphere tunnelled (0.002 everywhere let 2 to 4 % through);
- restitution 0 and some angular damping (PhysX has no rolling friction: spheres would roll
  across the table for ever).

The spheres are ordinary dynamic actors, so ManiSkill's ``get_state_dict`` holds them (at some cost:
13-27 ms for 200-400 of them). Positions come out batched, ``positions() -> [N, K, 3]``, for the
pure predicates of :mod:`roboseek_ms.tasks.predicates`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sapien
import torch
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.reconstruct.objects import granular_positions

CONTACT_OFFSET = 0.002
"""m, on the particle shapes only (the scene keeps ManiSkill's 0.02: tasks.md, 3.2)."""


@dataclass(frozen=True)
class GranularSpec:
    """A fill: ``count`` spheres of ``radius`` m and ``mass`` kg each, ``friction`` (static,
    dynamic), ``angular_damping``, and a colour. A task's fill comes from this spec in every world
    (the pipeline captures and reconstructs the containers, not the fill)."""

    name: str
    count: int
    radius: float
    mass: float
    friction: tuple[float, float] = (0.2, 0.15)
    angular_damping: float = 0.5
    rgba: tuple = (0.97, 0.97, 0.95, 1.0)
    max_depenetration_velocity: float | None = None
    """m/s: the most PhysX may push a particle out of an overlap per step (None: PhysX's default,
    unbounded). A tool pressed into a pile of light pieces squeezes them into each other and the
    container; unbounded, the pile burst (Scoop Cereal: pieces at 4 m/s, the bowl thrown 13 cm)."""

    def __post_init__(self):
        for f, v, ok in (("count", self.count, self.count >= 0), ("radius", self.radius, self.radius > 0),
                         ("mass", self.mass, self.mass > 0), ("angular_damping", self.angular_damping,
                                                              self.angular_damping >= 0)):
            if not ok:
                raise ValueError(f"GranularSpec {self.name!r}: field {f!r} out of range, got {v!r}")
        if self.max_depenetration_velocity is not None and not self.max_depenetration_velocity > 0:
            raise ValueError(f"GranularSpec {self.name!r}: field 'max_depenetration_velocity' must be > 0 m/s or None, "
                             f"got {self.max_depenetration_velocity!r}")
        if len(self.friction) != 2 or min(self.friction) < 0:
            raise ValueError(f"GranularSpec {self.name!r}: field 'friction' must be (static, dynamic) >= 0, "
                             f"got {self.friction!r}")


class GranularFill:
    """``spec.count`` sphere actors in ``scene`` (in every sub-scene), one merged view ``actor``."""

    def __init__(self, scene, spec: GranularSpec, contact_offset: float = CONTACT_OFFSET):
        self.scene, self.spec = scene, spec
        r, m = float(spec.radius), float(spec.mass)
        self.material = sapien.pysapien.physx.PhysxMaterial(float(spec.friction[0]), float(spec.friction[1]), 0.0)
        self.particles: list[Actor] = []
        for i in range(spec.count):
            b = scene.create_actor_builder()
            b.add_sphere_collision(radius=r, material=self.material)
            b.add_sphere_visual(radius=r, material=sapien.render.RenderMaterial(base_color=list(spec.rgba)))
            b.set_mass_and_inertia(m, sapien.Pose(), [0.4 * m * r * r] * 3)
            # parked apart, far under the table, until an episode lays the fill out
            b.initial_pose = sapien.Pose([0.05 * i, 0.0, -5.0])
            a = b.build(name=f"{spec.name}_{i}")
            for body in a._bodies:
                body.set_angular_damping(float(spec.angular_damping))
                if spec.max_depenetration_velocity is not None:
                    body.set_max_depenetration_velocity(float(spec.max_depenetration_velocity))
                for s in body.collision_shapes:
                    s.set_contact_offset(float(contact_offset))
            self.particles.append(a)
        self.actor = Actor.merge(self.particles, spec.name) if self.particles else None

    @property
    def count(self) -> int:
        return len(self.particles)

    def positions(self) -> torch.Tensor:
        """[N, K, 3] world positions of the K particles in each of the N sub-scenes."""
        n = self.scene.num_envs
        if self.actor is None:
            return torch.zeros(n, 0, 3, device=self.scene.device)
        return self.actor.pose.p.reshape(self.count, n, 3).transpose(0, 1)

    def velocities(self) -> torch.Tensor:
        """[N, K, 3] linear velocities."""
        n = self.scene.num_envs
        if self.actor is None:
            return torch.zeros(n, 0, 3, device=self.scene.device)
        return self.actor.get_linear_velocity().reshape(self.count, n, 3).transpose(0, 1)

    def set_positions(self, pos, env_idx: torch.Tensor | None = None) -> None:
        """Teleport the particles of the envs ``env_idx`` (all: None) to ``pos`` [b, K, 3], at rest."""
        if self.actor is None:
            return
        pos = torch.as_tensor(pos, dtype=torch.float32, device=self.scene.device)
        b = pos.shape[0]
        if pos.shape[1:] != (self.count, 3):
            raise ValueError(f"GranularFill {self.spec.name!r}: positions must be [b, {self.count}, 3], "
                             f"got {list(pos.shape)}")
        flat = pos.transpose(0, 1).reshape(-1, 3)  # the merged view's order: particle-major
        q = torch.zeros(len(flat), 4, device=flat.device)
        q[:, 0] = 1.0
        if self.scene.gpu_sim_enabled or env_idx is None or b == self.scene.num_envs:
            self.actor.set_pose(Pose.create_from_pq(p=flat, q=q))
            self.actor.set_linear_velocity(torch.zeros_like(flat))
            self.actor.set_angular_velocity(torch.zeros_like(flat))
            return
        for k, a in enumerate(self.particles):  # a subset of the CPU simulator's sub-scenes
            for j, e in enumerate(torch.as_tensor(env_idx).tolist()):
                body = a._bodies[e]
                body.set_pose(sapien.Pose(pos[j, k].tolist()))
                body.set_linear_velocity([0.0, 0.0, 0.0])
                body.set_angular_velocity([0.0, 0.0, 0.0])

    def layout(self, center_xy, radius_xy: float, floor_z: float, seed: int = 0) -> np.ndarray:
        """[K, 3]: the fill laid out in an upright container (a lattice, layer over layer from the
        floor at ``floor_z``, each in the disc of ``radius_xy`` about ``center_xy``;
        :func:`roboseek_ms.reconstruct.objects.granular_positions`)."""
        return granular_positions(self.count, center_xy, radius_xy, floor_z, float(self.spec.radius), seed=seed)

    def set_physics(self, env: int, friction_scale: float = 1.0, mass_scale: float = 1.0) -> None:
        """Scale the particles' friction and mass in sub-scene ``env`` (proxy-real's per-episode draw)."""
        fs, ms = float(friction_scale), float(mass_scale)
        mat = sapien.pysapien.physx.PhysxMaterial(self.spec.friction[0] * fs, self.spec.friction[1] * fs, 0.0)
        m = float(self.spec.mass) * ms
        r = float(self.spec.radius)
        for a in self.particles:
            body = a._bodies[env]
            for s in body.collision_shapes:
                s.set_physical_material(mat)
            body.set_mass(m)
            body.set_inertia([0.4 * m * r * r] * 3)


def sphere_volume_ml(spec: GranularSpec) -> float:
    """The fill's volume in millilitres (its spheres' total)."""
    return spec.count * 4.0 / 3.0 * math.pi * spec.radius ** 3 * 1e6
