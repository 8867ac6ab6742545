"""Batched physics of the agent in many houses: one MJX model structure, per-house geom values.

``World(spec)`` is the static shell: it builds the MJX template (``template_xml(spec)``) once.
``world.batched_model(houses)`` fills the template's box geoms from a batch of houses and
returns the in_axes tree, so a ``vmap`` over houses runs every house under ONE compile (only
values change; geom types and counts are the template's).

The pure single-env functions ``collides`` and ``step_pose`` take such a model (one house's
slice inside the vmap). ``collides_mjx`` asks MJX collision detection (kinematics, then the
agent's capsule against every box slot; parked slots sit 50 m below the floor and never touch
it). ``collides``, the default, gives the same answer in closed form: every geom but the agent's
is an axis-aligned box (the template sets no rotations and a house sets none) and the capsule is
vertical, so its distance to a box splits into a 2D point-rectangle distance and a 1D
interval gap. That is a few fused element-wise ops per slot instead of MJX's general
capsule-box routine. Tests check it against plain MuJoCo on random poses; MJX agrees except
for a few corner contacts that its routine misses and MuJoCo finds (cf. google-deepmind/mujoco
issue 1473), so the closed form is the more faithful of the two.

Tunnelling: a forward step moves the capsule 0.25 m, less than its 0.36 m diameter, so the start
and end discs overlap and a wall (>= 0.1 m thick) cannot lie between two free poses: from a
free start the wall face is >= 0.18 m ahead, so a free end needs the far face <= 0.25 - 0.18 =
0.07 m beyond the start, i.e. a wall thickness < 0. The only thing the end check alone misses is a
box corner grazing the sides of the swept band; checking the midpoint too bounds that graze to
under 1.2 cm (0.18 - sqrt(0.18^2 - 0.0625^2)), so each forward step tests two poses.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from sims.house import House, HouseSpec
from sims.mjcf import template_xml

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
FORWARD_STEP = 0.25  # m
TURN_ANGLE = np.deg2rad(30.0)  # rad

# The mjx.Model fields a house sets; everything else is the template's.
HOUSE_FIELDS = ("geom_pos", "geom_size", "geom_rgba", "geom_rbound", "geom_aabb")


class World:
    """Static shell: the MJX template of one ``HouseSpec`` (nothing traced is stored here).

    Attributes:
      spec: the capacities; G = spec.max_boxes box geoms, then the agent's capsule (geom G).
      mj_model: the template as a plain ``mujoco.MjModel`` (all slots parked).
      model: ``mjx.put_model(mj_model)``.
    """

    def __init__(self, spec: HouseSpec = HouseSpec()):
        self.spec = spec
        self.mj_model = mujoco.MjModel.from_xml_string(template_xml(spec))
        m = self.mj_model
        # ``collides``'s closed form holds for axis-aligned boxes and one vertical capsule.
        assert np.all(m.geom_type[:-1] == mujoco.mjtGeom.mjGEOM_BOX)
        assert m.geom_type[-1] == mujoco.mjtGeom.mjGEOM_CAPSULE
        assert np.all(m.geom_quat[:-1] == (1, 0, 0, 0)) and np.all(m.geom_pos[-1, :2] == 0)
        _, x, y, _ = m.geom_quat[-1]  # the capsule's axis (its rotated z) must be +-z
        assert np.isclose(abs(1 - 2 * (x * x + y * y)), 1.0)
        # this process's device: in a multi-process group jax.devices()[0] is process 0's
        self.model = mjx.put_model(m, device=jax.local_devices()[0])

    @classmethod
    def for_houses(cls, houses: House) -> World:
        """The shell whose box slots match ``houses`` (G = box_pos.shape[-2]; only G shapes the
        template)."""
        return cls(HouseSpec(max_boxes=np.shape(houses.box_pos)[-2]))

    def house_fields(self, houses: House) -> dict[str, jax.Array]:
        """The HOUSE_FIELDS values for a house (G, ...) or a batch (B, G, ...) of houses.

        Box slots take the house's values (alpha 0 where a slot is invalid); the agent geom's
        row stays the template's.
        """
        g = self.spec.max_boxes
        half = jnp.asarray(houses.box_half, jnp.float32)
        if half.shape[-2] != g:
            raise ValueError(f"houses have {half.shape[-2]} box slots, spec has {g}")
        lead = half.shape[:-2]
        rgba = jnp.asarray(houses.box_rgba, jnp.float32)
        rgba = rgba.at[..., 3].multiply(jnp.asarray(houses.box_valid, jnp.float32))
        boxes = {
            "geom_pos": jnp.asarray(houses.box_pos, jnp.float32),
            "geom_size": half,
            "geom_rgba": rgba,
            "geom_rbound": jnp.linalg.norm(half, axis=-1),
            "geom_aabb": jnp.concatenate([jnp.zeros_like(half), half], axis=-1),
        }
        out = {}
        for name, value in boxes.items():
            agent_row = jnp.asarray(getattr(self.model, name))[g:]
            agent_row = jnp.broadcast_to(agent_row, lead + agent_row.shape)
            out[name] = jnp.concatenate([value.astype(agent_row.dtype), agent_row], axis=len(lead))
        return out

    def batched_model(self, houses: House) -> tuple[mjx.Model, mjx.Model]:
        """(model, in_axes): the template with HOUSE_FIELDS taken from ``houses``.

        For a batch (box_pos (B, G, 3)) those fields carry a leading axis B and in_axes marks
        them 0 (None elsewhere), ready for ``jax.vmap(f, in_axes=(in_axes, ...))``. For one
        house (box_pos (G, 3)) the model is unbatched and in_axes is all None.
        """
        fields = self.house_fields(houses)
        model = self.model.tree_replace(fields)
        axis = 0 if np.ndim(houses.box_pos) == 3 else None
        in_axes = jax.tree_util.tree_map(lambda _: None, self.model)
        in_axes = in_axes.tree_replace({name: axis for name in fields})
        return model, in_axes


def collides(model: mjx.Model, pose_xyyaw: jax.Array) -> jax.Array:
    """Whether the agent at pose (x m, y m, yaw rad) (3,) penetrates any box; () bool.

    The capsule (radius r, axis from z0 to z1 at the pose's x, y) penetrates a box iff the
    distance from its axis segment to the box is below r: with d_xy the distance from (x, y) to
    the box's footprint and d_z the gap between [z0, z1] and the box's z extent, d_xy^2 + d_z^2
    < r^2. Same answer as ``collides_mjx`` (away from exact touching), without MJX's pipeline.
    """
    agent = model.ngeom - 1
    radius, half_len = model.geom_size[agent, 0], model.geom_size[agent, 1]
    z_mid = model.body_pos[-1, 2] + model.geom_pos[agent, 2]
    centre, half = model.geom_pos[:agent], model.geom_size[:agent]
    xy = jnp.asarray(pose_xyyaw, jnp.float32)[:2]
    d_xy = jnp.maximum(jnp.abs(xy - centre[:, :2]) - half[:, :2], 0.0)
    d_z = jnp.maximum(jnp.abs(z_mid - centre[:, 2]) - half[:, 2] - half_len, 0.0)
    return jnp.any(jnp.sum(d_xy * d_xy, axis=-1) + d_z * d_z < radius * radius)


def collides_mjx(model: mjx.Model, pose_xyyaw: jax.Array) -> jax.Array:
    """``collides`` through MJX (the reference path); () bool.

    Runs MJX kinematics and collision detection and looks for a contact of ``agent_geom`` (the
    last geom) with negative distance.
    """
    data = mjx.make_data(model).replace(qpos=jnp.asarray(pose_xyyaw, jnp.float32))
    data = mjx.collision(model, mjx.kinematics(model, data))
    contact = data._impl.contact  # mjx 3.17 keeps contacts in the JAX implementation's data
    agent = model.ngeom - 1
    mine = (contact.geom1 == agent) | (contact.geom2 == agent)
    return jnp.any(mine & (contact.dist < 0.0))


def step_pose(model: mjx.Model, pose: jax.Array, action: jax.Array, collide=collides
              ) -> tuple[jax.Array, jax.Array]:
    """One habitat action: (new pose (3,), blocked () bool).

    MOVE_FORWARD moves 0.25 m along the heading unless the end pose or the midpoint collides;
    then the agent stays put (no sliding) and ``blocked`` is True. TURN_LEFT / TURN_RIGHT add
    +-30 deg to yaw (wrapped to [-pi, pi)); the capsule is round, so a turn never collides.
    STOP leaves the pose unchanged. ``collide`` is ``collides`` or ``collides_mjx``.
    """
    pose = jnp.asarray(pose, jnp.float32)
    x, y, yaw = pose[0], pose[1], pose[2]
    step = FORWARD_STEP * jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)])
    probes = jnp.stack([pose + step, pose + 0.5 * step])
    hit = jnp.any(jax.vmap(collide, in_axes=(None, 0))(model, probes))
    forward = action == MOVE_FORWARD
    blocked = forward & hit
    turn = jnp.where(action == TURN_LEFT, TURN_ANGLE,
                     jnp.where(action == TURN_RIGHT, -TURN_ANGLE, 0.0))
    yaw = jnp.mod(yaw + turn + jnp.pi, 2 * jnp.pi) - jnp.pi
    moved = forward & ~hit
    new = jnp.stack([jnp.where(moved, probes[0, 0], x), jnp.where(moved, probes[0, 1], y), yaw])
    return new, blocked
