"""The Verti-4-Wheeler as a MuJoCo model, built from named parameters.

Body tree: a free-floating ``chassis`` (frame ``base_link``: origin at the footprint
centre at wheel-axle height when the suspension is at rest under load) with four corner
bodies on vertical slide joints (independent spring-damper suspension). The front
corners carry a steering hinge (Ackermann geometry is applied by :func:`ackermann`); every
wheel spins on a hinge driven by a velocity servo, all four at one commanded speed
(locked differentials). The terrain is a MuJoCo height field (``terrain`` geom).

MuJoCo conventions relied on (see ``shared/REFERENCE.md``): angles in radians via
``<compiler angle="radian"/>``; ``hfield_data`` is row-major ``[nrow, ncol]`` with row r at
y and column c at x, row 0 at -y; vehicle geoms only collide with the terrain
(contype/conaffinity), never with each other.

Tyres are ellipsoids (radius x radius x half-width): a rounded tyre shoulder, as on crawler
tyres, and about half the contacts (and 1.6x the speed) of cylinders against a height
field, with about 3 mm of penetration at a 4 ms step.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from taljax.robot import VehicleParams, ackermann, turning_radius  # noqa: F401  (the robot, named here too)
from taljax.terrain import Terrain

WHEELS = ("fl", "fr", "rl", "rr")  # front-left, front-right, rear-left, rear-right
GRAVITY = 9.81


def _hfield_layout(terrain: Terrain):
    """Terrain -> (size, position, normalised row-major data) for a MuJoCo hfield."""
    h = terrain.heights.astype(np.float64)
    zmin, zmax = float(h.min()), float(h.max())
    sz = max(zmax - zmin, 1e-3)
    x0, x1, y0, y1 = terrain.extent
    size = ((x1 - x0) / 2, (y1 - y0) / 2, sz, 0.2)
    pos = ((x0 + x1) / 2, (y0 + y1) / 2, zmin)
    data = ((h - zmin) / sz).T  # [ny, nx]: MuJoCo rows run along y
    return size, pos, np.ascontiguousarray(data, dtype=np.float32).ravel()


_VEHICLE_GEOM = 'contype="0" conaffinity="1" condim="3"'


def _suspension(p: VehicleParams) -> tuple[float, float]:
    """Spring stiffness (N/m) and damping (N s/m) of one corner: stiffness from the static sag
    under a quarter of the sprung weight; the spring reference sits one sag below rest so
    that rest is at q = 0."""
    load = p.chassis_mass * GRAVITY / 4
    k = load / p.suspension_sag
    return k, 2 * p.suspension_damping_ratio * math.sqrt(k * p.chassis_mass / 4)


def _hull(p: VehicleParams) -> tuple[str, float, float]:
    """The chassis collision geoms (MJCF), the visual body's half height and centre (m).

    Spheres on the skid plate, the body's corners and the roof: a few small spheres cost far
    less against a height field than boxes of the body's size (MuJoCo tests every hfield
    prism under a geom's bounding box), and they still catch high-centering on rocks and
    the body landing on its side or roof."""
    r, L2, T2 = p.wheel_radius, p.wheelbase / 2, p.track / 2
    rb, rc = 0.02, 0.035
    belly_z = -(r - p.ground_clearance) + rb
    body_bottom = belly_z - rb
    body_top = p.height - r
    spheres = [(sx * 0.4 * L2, sy * 0.3 * T2, belly_z, rb) for sx in (-1, 0, 1) for sy in (-1, 1)]
    spheres += [(sx * (p.length / 2 - rc), sy * (T2 - rc), body_top - rc - 0.03, rc)
                for sx in (-1, 1) for sy in (-1, 1)]
    spheres += [(sx * 0.25 * p.length, 0.0, body_top - rc, rc) for sx in (-1, 1)]
    chassis = "".join(
        f'\n      <geom name="hull{i}" type="sphere" size="{rad}" pos="{x} {y} {z}" {_VEHICLE_GEOM} '
        f'friction="0.6 0.02 0.002" mass="0" group="3"/>' for i, (x, y, z, rad) in enumerate(spheres))
    body_half_h = (body_top - body_bottom) / 2
    return chassis, body_half_h, body_bottom + body_half_h


def _corners(p: VehicleParams) -> str:
    """The four suspension corners (MJCF), front ones with a steering knuckle, each with its wheel."""
    r = p.wheel_radius
    k, c = _suspension(p)
    iw = 0.5 * p.wheel_mass * r**2
    iw_t = p.wheel_mass * (3 * r**2 + p.wheel_width**2) / 12

    def wheel(name):
        return f"""
            <body name="wheel_{name}">
              <joint name="spin_{name}" type="hinge" axis="0 1 0" damping="0.002" armature="0.0005"/>
              <inertial pos="0 0 0" mass="{p.wheel_mass}" diaginertia="{iw_t} {iw} {iw_t}"/>
              <geom name="tyre_{name}" type="ellipsoid" size="{r} {r} {p.wheel_width / 2}" euler="{math.pi / 2} 0 0"
                    {_VEHICLE_GEOM} friction="{p.friction} 0.02 0.002" rgba="0.1 0.1 0.1 1"/>
            </body>"""

    def corner(name, x, y, front):
        inner = wheel(name)
        if front:
            inner = f"""
          <body name="knuckle_{name}">
            <joint name="steer_{name}" type="hinge" axis="0 0 1" range="-0.6 0.6" limited="true" damping="0.3" armature="0.001"/>
            <inertial pos="0 0 0" mass="0.01" diaginertia="1e-5 1e-5 1e-5"/>{inner}
          </body>"""
        return f"""
        <body name="corner_{name}" pos="{x} {y} 0">
          <joint name="susp_{name}" type="slide" axis="0 0 1" range="{-p.suspension_travel} {p.suspension_travel}"
                 limited="true" stiffness="{k}" springref="{-p.suspension_sag}" damping="{c}" armature="0.01"/>
          <inertial pos="0 0 0" mass="{p.upright_mass}" diaginertia="1e-5 1e-5 1e-5"/>{inner}
        </body>"""

    L2, T2 = p.wheelbase / 2, p.track / 2
    return "".join([corner("fl", L2, T2, True), corner("fr", L2, -T2, True),
                    corner("rl", -L2, T2, False), corner("rr", -L2, -T2, False)])


def _actuators(p: VehicleParams) -> str:
    """Velocity drives on the four wheels, position servos on the two steering knuckles (MJCF)."""
    drive = "".join(
        f'<velocity name="drive_{w}" joint="spin_{w}" kv="{p.drive_gain}" '
        f'forcerange="{-p.wheel_torque_max} {p.wheel_torque_max}" forcelimited="true"/>' for w in WHEELS)
    steer = "".join(
        f'<position name="steer_{w}" joint="steer_{w}" kp="{p.steer_gain}" ctrlrange="-0.6 0.6" ctrllimited="true"/>'
        for w in ("fl", "fr"))
    return drive + steer


def _ground(p: VehicleParams, terrain: Terrain) -> tuple[str, str]:
    """The ground geom and its asset (MJCF): a height field, or a plane for flat ground (one
    contact per wheel instead of one per hfield prism)."""
    nx, ny = terrain.shape
    size, pos, _ = _hfield_layout(terrain)
    attr = f'contype="1" conaffinity="0" friction="{p.friction} 0.02 0.002" rgba="0.55 0.5 0.45 1"'
    if bool(np.ptp(terrain.heights) == 0.0):
        return (f'<geom name="terrain" type="plane" size="{size[0]} {size[1]} 0.1" '
                f'pos="{pos[0]} {pos[1]} {pos[2]}" {attr}/>'), ""
    return (f'<geom name="terrain" type="hfield" hfield="terrain" pos="{pos[0]} {pos[1]} {pos[2]}" {attr}/>',
            f'<hfield name="terrain" nrow="{ny}" ncol="{nx}" size="{size[0]} {size[1]} {size[2]} {size[3]}"/>')


def build_mjcf(params: VehicleParams, terrain: Terrain, timestep: float = 0.004) -> str:
    """MJCF text of the vehicle on ``terrain`` (hfield data is filled in by :func:`build_model`)."""
    params.validate()
    p = params
    r, T2 = p.wheel_radius, p.track / 2
    # Chassis inertia as a solid box of the body's outer size.
    lx, ly, lz = p.length, p.width - 2 * p.wheel_width, p.height - p.ground_clearance
    ixx = p.chassis_mass / 12 * (ly**2 + lz**2)
    iyy = p.chassis_mass / 12 * (lx**2 + lz**2)
    izz = p.chassis_mass / 12 * (lx**2 + ly**2)
    chassis, body_half_h, body_z = _hull(p)
    ground, hfield = _ground(p, terrain)
    return f"""<mujoco model="verti4wheeler">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" gravity="0 0 {-GRAVITY}"/>
  <default><geom solref="{2.5 * timestep} 1" solimp="0.95 0.99 0.001"/></default>
  <asset>{hfield}</asset>
  <worldbody>
    {ground}
    <body name="chassis" pos="0 0 {r + 0.05}">
      <freejoint name="root"/>
      <inertial pos="0 0 {p.com_height}" mass="{p.chassis_mass}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom name="body" type="box" size="{p.length / 2} {T2 - 0.01} {body_half_h}" pos="0 0 {body_z}"
            contype="0" conaffinity="0" group="1" mass="0" rgba="0.8 0.2 0.1 1"/>{chassis}{_corners(p)}
    </body>
  </worldbody>
  <actuator>{_actuators(p)}</actuator>
</mujoco>"""


def build_model(params: VehicleParams, terrain: Terrain, timestep: float = 0.004) -> mujoco.MjModel:
    """Compile the vehicle on ``terrain`` and load the height field data."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(params, terrain, timestep))
    if model.nhfield:
        model.hfield_data[:] = _hfield_layout(terrain)[2]
    return model
