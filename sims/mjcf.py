"""MJCF of a house: every box slot as a static geom, plus the agent (a capsule with a camera).

Geom ids: the G box slots come first, named ``g{i}`` in slot order (geom id == slot index), the
agent's capsule ``agent_geom`` is geom G. Parked (invalid) slots stay in the model with alpha 0,
so one model structure serves every house of a ``HouseSpec``: ``template_xml(spec)`` is the
model that ``sims.world`` batches, ``house_to_mjcf(house)`` the same with one house's values
(plain MuJoCo scenes, exports, independent checks).

Collision filtering: boxes have contype 1 / conaffinity 0, the agent contype 0 / conaffinity 1,
so only agent-box pairs exist (static worldbody geoms never pair with each other anyway).
"""
from __future__ import annotations

import math

import numpy as np

from sims.house import House, HouseSpec, empty_house

AGENT_RADIUS = 0.18  # m (habitat's agent radius)
AGENT_HEIGHT = 0.88  # m: top of the capsule and camera height
AGENT_CLEARANCE = 0.05  # m: capsule bottom above the floor, so the floor never touches it
CAMERA_HFOV_DEG = 79.0


def fovy_deg(hfov_deg: float, width: int, height: int) -> float:
    """MuJoCo's vertical field of view (degrees) for a pinhole of horizontal FOV hfov_deg."""
    return math.degrees(2 * math.atan(math.tan(math.radians(hfov_deg) / 2) * height / width))


def fmt(v) -> str:
    """Numbers as an MJCF attribute value ("1 2.5 0")."""
    return " ".join(f"{float(x):.6g}" for x in v)


def box_geoms(box_pos, box_half, box_rgba, box_valid) -> list[str]:
    """One static box geom line per slot (G,), named ``g{i}``; invalid slots get alpha 0."""
    lines = []
    for i in range(box_pos.shape[0]):
        rgba = np.array(box_rgba[i], np.float64)
        if not box_valid[i]:
            rgba[3] = 0.0  # mjx.ray and renderers skip alpha-0 geoms
        lines.append(f'    <geom name="g{i}" type="box" pos="{fmt(box_pos[i])}" '
                     f'size="{fmt(box_half[i])}" rgba="{fmt(rgba)}" '
                     'contype="1" conaffinity="0"/>')
    return lines


def agent_body(hfov_deg: float, width: int, height: int) -> list[str]:
    """Agent body: slide x, slide y, hinge yaw; capsule from 0.05 m to 0.88 m; level camera.

    MuJoCo cameras look along their -z with +y up in the image; xyaxes (0 -1 0, 0 0 1) puts the
    image x axis (right) on the body's -y and up on +z, so the camera looks along +x at yaw 0.
    """
    z0 = AGENT_CLEARANCE + AGENT_RADIUS
    z1 = AGENT_HEIGHT - AGENT_RADIUS
    return [
        '    <body name="agent" pos="0 0 0">',
        '      <joint name="agent_x" type="slide" axis="1 0 0" limited="false"/>',
        '      <joint name="agent_y" type="slide" axis="0 1 0" limited="false"/>',
        '      <joint name="agent_yaw" type="hinge" axis="0 0 1" limited="false"/>',
        f'      <geom name="agent_geom" type="capsule" fromto="0 0 {z0:.6g} 0 0 {z1:.6g}" '
        f'size="{AGENT_RADIUS}" material="agent" contype="0" conaffinity="1" mass="30"/>',
        f'      <camera name="rgbd" pos="0 0 {AGENT_HEIGHT}" xyaxes="0 -1 0 0 0 1" '
        f'fovy="{fovy_deg(hfov_deg, width, height):.6g}"/>',
        '    </body>',
    ]


def _xml(box_pos, box_half, box_rgba, box_valid, centre, hfov_deg, width, height) -> str:
    lines = [
        '<mujoco model="ofjax_house">',
        '  <compiler angle="radian"/>',
        '  <option gravity="0 0 0"/>',
        f'  <visual><global offwidth="{width}" offheight="{height}"/>'
        '<headlight ambient="0.5 0.5 0.5" diffuse="0.3 0.3 0.3"/></visual>',
        # mjx.ray gathers from the material table, so the model needs at least one material;
        # the boxes do not use it, so their own rgba (alpha 0 for parked slots) decides.
        '  <asset><material name="agent" rgba="0.9 0.5 0.1 1"/></asset>',
        '  <worldbody>',
        f'    <light name="sun" directional="true" pos="{fmt(centre)} 10" dir="0.2 0.3 -1"/>',
        *box_geoms(box_pos, box_half, box_rgba, box_valid),
        *agent_body(hfov_deg, width, height),
        '  </worldbody>',
        '</mujoco>',
    ]
    return "\n".join(lines)


def house_to_mjcf(house: House, camera_hfov_deg: float = CAMERA_HFOV_DEG, width: int = 640,
                  height: int = 480) -> str:
    """MJCF text of one (unbatched) house that ``mujoco.MjModel.from_xml_string`` loads.

    Args:
      house: a single House (box arrays (G, ...)).
      camera_hfov_deg: horizontal field of view of camera ``rgbd``, degrees.
      width, height: image size, pixels (sets fovy and the offscreen buffer).
    """
    if np.ndim(house.box_pos) != 2:
        raise ValueError(f"house_to_mjcf takes one house, got box_pos {np.shape(house.box_pos)}")
    b = np.asarray(house.bounds)
    centre = ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2)
    return _xml(np.asarray(house.box_pos), np.asarray(house.box_half), np.asarray(house.box_rgba),
                np.asarray(house.box_valid), centre, camera_hfov_deg, width, height)


def template_xml(spec: HouseSpec = HouseSpec(), camera_hfov_deg: float = CAMERA_HFOV_DEG,
                 width: int = 640, height: int = 480) -> str:
    """The MJCF of an empty house of ``spec`` (all G slots parked): the batched MJX template."""
    f = empty_house(spec)
    return _xml(f["box_pos"], f["box_half"], f["box_rgba"], f["box_valid"], (8.0, 8.0),
                camera_hfov_deg, width, height)
