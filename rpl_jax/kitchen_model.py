"""The Franka kitchen model: the stock FrankaKitchen-v1 scene, or that scene edited in code with `mujoco.MjSpec`.

`KitchenModelConfig.scene` picks the model: "edited" (the default; MJX's JAX engine accepts it and runs it fast)
or "stock" (the unedited scene with its meshes and every collision, only the solver options set; MJX's Warp engine
and C MuJoCo run it, the JAX engine does not). `engine` picks MJX's engine (`rpl_jax.engine`), and
`max_worlds` / `contacts_per_world` / `constraints_per_world` size the Warp engine's preallocated buffers.

The scene is the adept/D4RL kitchen of the paper as shipped by `gymnasium-robotics` (FrankaKitchen-v1). The XML is
read from the installed package (its folder is located without importing it) or from `$RPL_KITCHEN_ASSETS`, which
points at a `kitchen_franka/` folder. Every edit below keeps the qpos/qvel/ctrl layout (nq=30, nv=29, nu=9), so the
reference's initial state, element indices and goals carry over unchanged.

Edits of the "edited" scene, and why (BENCHMARKS.md, "Parity", has the measurements behind them):
1. Inertias frozen. Every moving body gets an explicit inertial equal to the stock compiled one, so that replacing,
   resizing or dropping geoms below cannot change the dynamics (the stock model derives inertia from its geoms).
2. Collision whitelist. The stock scene makes ~3,700 candidate geom pairs (7,445 contact slots); MJX evaluates every
   candidate pair every step with fixed-size arrays, so slots set the cost. Three contype/conaffinity bits keep
   only the contacts the seven manipulations need:
     SUPPORT  kettle corner spheres and spout <-> floor, oven top and counter tops (the kettle rests on them);
     INTERACT gripper <-> microwave door and handle, slide door and handle, right hinge door and handle, the bars
              of knobs 2 and 4 (bottom and top burner), the light-switch lever;
     KETTLE   gripper <-> kettle body and handle;
     ARM      links 5-6 and the hand <-> links 0-1 and the pedestal (capsules fitted to the link meshes), the
              self-contacts a folded arm makes in the stock model.
   Otherwise the arm links and the pedestal collide with nothing (as the gripper does not collide with static furniture by
   default: `KitchenModelConfig.gripper_vs_furniture` turns that on, at the price of more slots).
3. MJX-supported shapes. MJX has no cylinder-box/cylinder-mesh colliders: collision cylinders become capsules of
   the same radius and length, the hand's collision mesh becomes its bounding box, and each finger's stack of 12
   capsules becomes one pad box fitted around them. The kettle's base box rests on eight small corner spheres
   instead of its own faces: MJX's box-box collider gives one (repeated) contact point for a box lying almost flat on
   another, where C MuJoCo gives the four corners, so in MJX the resting kettle balanced on a corner and crept.
4. Lean physics model. Static bodies are fused into their parents and purely visual geoms dropped from the physics
   model (`fuse_static`, `discard_visual`), which makes fewer kinematic tree levels and geoms for every step; the
   render model keeps all visual geoms and has the same qpos layout, so rendering uses the physics qpos directly.
5. Contact dimensionality at most 3 (sliding friction only). The stock fingers carry condim 6 and 4 and the kettle
   condim 4 (torsional/rolling friction), which makes MJX's solver carry 2,642 constraint rows per world; clamped
   to 3 it carries 1,594, with the same parity against FrankaKitchen-v1 and the scripted primitives (knob twists
   included) as reliable or more (BENCHMARKS.md, "Parity").
6. Solver options (timestep, iterations, line-search iterations, cone) are configurable; the defaults are chosen by
   the parity test against FrankaKitchen-v1 and by the GPU benchmark (BENCHMARKS.md, "Parity" and "Env
   throughput").
7. Zero contact margins. MJX's convex colliders (every pair with a box; sphere- and capsule-box) report a contact
   only once the geoms penetrate, ignoring the margin, while C MuJoCo and MJX's analytic colliders make it active
   from dist < margin (stock: 0.001 per geom, 0.002 a pair). With the stock margins the two engines therefore saw
   different contact sets on the same model; with none they see the same. The kettle's corner spheres reach 2 mm
   below its box, so it still rests at the stock model's height. With edits 3 (kettle) and 7 the resting kettle
   holds still in MJX as in C MuJoCo (measured: BENCHMARKS.md, "Parity", "The resting kettle").
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
from pathlib import Path

import mujoco
import numpy as np

ASSETS_ENV_VAR = "RPL_KITCHEN_ASSETS"
_SCENE_XML = "kitchen_assets/kitchen_env_model.xml"
_ROBOT_CONFIG_XML = "franka_assets/franka_config.xml"

WARP_GRAPH_MODES = ("warp", "jax", "none", "warp_staged", "warp_staged_ex")  # warp.JaxCallableGraphMode, lower-case

SUPPORT, INTERACT, KETTLE, ARM = 1, 2, 4, 8

# Arm self-collision (bit ARM): folding the arm drives link 5/6 and the hand into the base, which the stock model
# resolves with mesh contacts (seen in the parity test with random actions). Capsules fitted to the link meshes.
_ARM_MOVING = ("panda0_link5", "panda0_link6")
_ARM_BASE = ("panda0_link0", "panda0_link1")
_PEDESTAL_BODY = ""

# Bodies whose collision geoms the gripper may touch (bit INTERACT), by the element they belong to.
_INTERACTIVE_BODIES = ("microdoorroot", "slidelink", "hingerightdoor", "knob 2", "knob 4", "lightswitchroot")
# Static furniture: only its top/support boxes hold the kettle (bit SUPPORT).
_SUPPORT_BODIES = ("world", "ovenroot", "counters")
# Furniture the gripper may also be made to collide with (gripper_vs_furniture).
# Only the large volume boxes of the oven and counters (and the floor) hold the kettle; the thin slabs on them add
# candidate pairs (MJX evaluates every one every step) without changing where the kettle can rest.
_SUPPORT_MIN_HALF_HEIGHT = 0.3
_FURNITURE_BODIES = ("ovenroot", "counters", "microroot", "hoodroot", "hingecab", "slide", "wallroot", "wall2")
_FINGER_BODIES = ("panda0_leftfinger", "panda0_rightfinger")
_HAND_BODY = "panda0_link7"
_KETTLE_BODY = "kettleroot"

_G = mujoco.mjtGeom

# Panda link pairs the stock scene tests for contact every step (their meshes' boxes overlap: link0-link1 in every
# play state, and link0 is welded to the world, so parent-child filtering keeps that pair) but that cannot touch
# within the joint limits: none penetrates in 20,000 uniformly random arm poses, where link5-link7 (not here) does
# in 12 % of them (`benchmarks.narrowphase_pairs`). Excluding them leaves the physics as it is and spares the
# meshes' narrowphase (`KitchenModelConfig.exclude_untouchable_links`).
UNTOUCHABLE_LINK_PAIRS = (("panda0_link0", "panda0_link1"), ("panda0_link0", "panda0_link3"),
                          ("panda0_link1", "panda0_link3"), ("panda0_link2", "panda0_link4"),
                          ("panda0_link3", "panda0_link5"))


SCENES = ("edited", "stock")


@dataclasses.dataclass(frozen=True)
class KitchenModelConfig:
    """Physics of the kitchen.

    Attributes:
      scene: "edited" (the MjSpec edits below) or "stock" (FrankaKitchen-v1's scene unedited; only timestep,
        iterations, ls_iterations, solver and cone apply to it; needs engine "warp" in MJX).
      engine: MJX engine, "auto" (Warp on a GPU where warp-lang is installed, else JAX), "jax" or "warp"
        (`rpl_jax.engine`). C MuJoCo paths ignore it.
      timestep: physics timestep in seconds; the env runs round(0.08 / timestep) substeps per control step.
      iterations: constraint solver iterations.
      ls_iterations: line-search iterations of the Newton solver.
      solver: "newton" or "cg".
      cone: "pyramidal" (stock) or "elliptic" friction cone.
      gripper_vs_furniture: also collide the gripper with static furniture (counters, cabinets, walls). Edited only.
      lean: fuse static bodies and drop visual geoms in the physics model (render model keeps them). Edited only.
      max_condim: clamp every colliding geom's contact dimensionality to this (None keeps the stock 3/4/6). Each
        pyramidal contact costs 2 (condim - 1) constraint rows in every solver iteration. Edited only.
      exclude_untouchable_links: exclude UNTOUCHABLE_LINK_PAIRS from collision (either scene; the edited one
        collides none of them anyway). The same physics (C MuJoCo trajectories bit for bit), fewer mesh-mesh
        narrowphase tests on the stock scene.
      max_worlds: Warp engine: the most worlds one jitted call steps (all vmapped axes together); the contact
        pool is sized for it. More worlds than this overflow the pool, and the env marks them invalid.
      contacts_per_world: Warp engine: contact slots per world (naconmax = contacts_per_world x max_worlds, one
        pool shared by all worlds: a busy world may use a quiet world's slots).
      constraints_per_world: Warp engine: constraint rows per world (njmax; a strict per-world limit).
      warp_graph_mode: Warp engine: who captures each `mjx.step`'s kernels as a CUDA graph (`WARP_GRAPH_MODES`):
        "warp" (MJX's default on a GPU: Warp captures and replays per call), "jax" (XLA captures, so the step can
        sit inside a larger XLA command buffer), "none" (plain launches), "warp_staged" / "warp_staged_ex" (Warp
        captures with staging buffers). Speed only; the physics is the same.
    """

    scene: str = "edited"
    engine: str = "auto"
    timestep: float = 0.008
    iterations: int = 4
    ls_iterations: int = 8
    solver: str = "newton"
    cone: str = "pyramidal"
    gripper_vs_furniture: bool = False
    lean: bool = True
    max_condim: int | None = 3
    exclude_untouchable_links: bool = False
    max_worlds: int = 2048
    contacts_per_world: int = 64
    constraints_per_world: int = 512
    warp_graph_mode: str = "warp"

    def __post_init__(self):
        from rpl_jax.engine import ENGINES

        if self.scene not in SCENES:
            raise ValueError(f"scene must be one of {list(SCENES)}, got {self.scene!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {list(ENGINES)}, got {self.engine!r}")
        if self.solver not in ("newton", "cg"):
            raise ValueError(f"solver must be one of ['newton', 'cg'], got {self.solver!r}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"cone must be one of ['pyramidal', 'elliptic'], got {self.cone!r}")
        if self.max_condim is not None and self.max_condim not in (1, 3, 4, 6):
            raise ValueError(f"max_condim must be one of [None, 1, 3, 4, 6], got {self.max_condim!r}")
        if self.warp_graph_mode not in WARP_GRAPH_MODES:
            raise ValueError(f"warp_graph_mode must be one of {list(WARP_GRAPH_MODES)}, got {self.warp_graph_mode!r}")
        for name in ("max_worlds", "contacts_per_world", "constraints_per_world"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        n = 0.08 / self.timestep
        if self.timestep <= 0 or abs(n - round(n)) > 1e-6:
            raise ValueError(f"timestep must divide the 0.08 s control period, got {self.timestep}")

    @property
    def substeps(self) -> int:
        return int(round(0.08 / self.timestep))


def assets_dir() -> Path:
    """The `kitchen_franka/` asset folder: `$RPL_KITCHEN_ASSETS`, else the installed gymnasium-robotics package.

    The package is located with `importlib.util.find_spec`, which does not import it (gymnasium-robotics imports
    gymnasium and its MuJoCo env machinery, which the GPU machine lacks and which we do not need for the assets).
    """
    override = os.environ.get(ASSETS_ENV_VAR)
    if override:
        path = Path(override)
        if not (path / _SCENE_XML).is_file():
            raise FileNotFoundError(f"${ASSETS_ENV_VAR}={override} has no {_SCENE_XML}")
        return path
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "kitchen assets not found: install gymnasium-robotics==1.4.2 or set "
            f"${ASSETS_ENV_VAR} to a kitchen_franka/ folder"
        )
    path = Path(list(spec.submodule_search_locations)[0]) / "envs" / "assets" / "kitchen_franka"
    if not (path / _SCENE_XML).is_file():
        raise FileNotFoundError(f"gymnasium-robotics at {path.parent} has no kitchen_franka/{_SCENE_XML}")
    return path


def scene_xml() -> Path:
    return assets_dir() / _SCENE_XML


def load_stock_model() -> mujoco.MjModel:
    """The unedited FrankaKitchen-v1 model (timestep 0.002, NEWTON 100/50), as the reference env compiles it."""
    return mujoco.MjModel.from_xml_path(str(scene_xml()))


def robot_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity bounds [9, 2] of the robot joints, read from the reference's franka_config.xml."""
    import xml.etree.ElementTree as ET

    root = ET.parse(assets_dir() / _ROBOT_CONFIG_XML).getroot()
    pos, vel = [], []
    for i in range(9):
        node = root.find(f"qpos{i}")
        pos.append([float(x) for x in node.get("pos_bound").split()])
        vel.append([float(x) for x in node.get("vel_bound").split()])
    return np.asarray(pos, np.float64), np.asarray(vel, np.float64)


def pos_noise_amp_all() -> np.ndarray:
    """Observation-noise amplitudes [29] of every dof (franka_config.xml; 0.1 rad for the robot joints)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(assets_dir() / _ROBOT_CONFIG_XML).getroot()
    return np.asarray([float(root.find(f"qpos{i}").get("pos_noise_amp")) for i in range(29)], np.float64)


def vel_noise_amp_all() -> np.ndarray:
    """Velocity observation-noise amplitudes [29] of every dof (franka_config.xml's vel_noise_amp)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(assets_dir() / _ROBOT_CONFIG_XML).getroot()
    return np.asarray([float(root.find(f"qpos{i}").get("vel_noise_amp")) for i in range(29)], np.float64)


def robot_pos_noise_amp() -> np.ndarray:
    """Observation-noise amplitudes [9] of the robot joints."""
    return pos_noise_amp_all()[:9]


def _rotmat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    return mat.reshape(3, 3)


def _mesh_to_capsule(g, stock: mujoco.MjModel, i: int) -> None:
    """Replace a mesh geom by a capsule along the principal axis of its vertices (body frame)."""
    mesh = stock.geom_dataid[i]
    start = stock.mesh_vertadr[mesh]
    verts = stock.mesh_vert[start:start + stock.mesh_vertnum[mesh]].astype(np.float64)
    verts = verts @ _rotmat(stock.geom_quat[i]).T + stock.geom_pos[i]
    center = verts.mean(0)
    axis = np.linalg.svd(verts - center)[2][0]
    along = (verts - center) @ axis
    radial = np.linalg.norm((verts - center) - np.outer(along, axis), axis=1)
    radius = float(np.percentile(radial, 75))  # a tight fit; the extreme vertices are flanges
    lo, hi = along.min() + radius, along.max() - radius
    if hi < lo:
        lo = hi = 0.5 * (along.min() + along.max())
    g.type = _G.mjGEOM_CAPSULE
    g.meshname = ""
    g.fromto = np.concatenate([center + lo * axis, center + hi * axis])
    g.size = np.array([radius, 0.0, 0.0])


_FOOT_RADIUS = 0.005
_STOCK_PAIR_MARGIN = 0.002  # 0.001 per geom in the stock scene; a pair's margin is the sum


def _add_corner_spheres(body, stock: mujoco.MjModel, i: int) -> None:
    """Eight small spheres in the corners of box geom `i` that carry its support contacts.

    MJX's box-box collider returns one contact point (repeated) for a box resting almost flat on another box, where C
    MuJoCo returns the four corners: the resting kettle then balances on one corner and creeps (2.8 mm and a 0.17 rad
    yaw in 150 steps, against < 0.01 mm in C; BENCHMARKS.md, "The resting kettle"). Sphere-box and sphere-plane
    contacts are exact in both engines, so the kettle rests on four points in either, and the top corners hold it if
    it tips over.
    """
    size, rot = stock.geom_size[i], _rotmat(stock.geom_quat[i])
    # The spheres reach the box's faces, and beyond its bottom by the stock pair margin: with zero margins (edit 7)
    # the kettle then rests where the stock model's margin held it, ~2 mm above the stove top.
    inner = np.maximum(size - _FOOT_RADIUS, 0.0)
    for k, signs in enumerate(np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)):
        foot = body.add_geom()
        foot.name = f"kettle_corner{k}"
        foot.type = _G.mjGEOM_SPHERE
        foot.size = np.array([_FOOT_RADIUS, 0.0, 0.0])
        drop = np.array([0.0, 0.0, _STOCK_PAIR_MARGIN if signs[2] < 0 else 0.0])
        foot.pos = stock.geom_pos[i] + rot @ (signs * inner - drop)
        foot.contype, foot.conaffinity = SUPPORT, 0
        foot.condim = int(stock.geom_condim[i])
        foot.friction = stock.geom_friction[i].copy()
        foot.solref = stock.geom_solref[i].copy()
        foot.solimp = stock.geom_solimp[i].copy()
        foot.margin = 0.0
        foot.group = 3
        foot.rgba = np.array([0.2, 0.2, 0.9, 0.0])


def _edit_collisions(spec: mujoco.MjSpec, stock: mujoco.MjModel, config: KitchenModelConfig) -> None:
    geoms = list(spec.geoms)
    if len(geoms) != stock.ngeom:
        raise RuntimeError("spec and compiled model disagree on the geom count")
    for i, g in enumerate(geoms):  # spec order is compiled order; checked so index-based lookups below are sound
        if int(g.type) != int(stock.geom_type[i]):
            raise RuntimeError(f"spec geom {i} has another type than the compiled model's")
    collides = [bool(stock.geom_contype[i] or stock.geom_conaffinity[i]) for i in range(stock.ngeom)]
    body_of = [stock.body(stock.geom_bodyid[i]).name for i in range(stock.ngeom)]
    gripper_bits = INTERACT | KETTLE | ARM | (SUPPORT if config.gripper_vs_furniture else 0)
    support_bodies = _FURNITURE_BODIES + ("world",) if config.gripper_vs_furniture else _SUPPORT_BODIES

    def capsule_from_cylinder(g, i):
        radius, half = stock.geom_size[i][:2]
        g.type = _G.mjGEOM_CAPSULE
        # Same end points: a capsule's half-length excludes its caps.
        g.size = np.array([radius, max(half - radius, 1e-3), 0.0])

    doomed, kettle_boxes = [], []
    for i, g in enumerate(geoms):
        g.contype, g.conaffinity = 0, 0
        g.margin = 0.0  # edit 7: MJX's convex colliders ignore margins, so none anywhere
        if not collides[i]:
            continue
        body, gtype = body_of[i], int(stock.geom_type[i])
        if body in _FINGER_BODIES:
            if gtype == _G.mjGEOM_CAPSULE:
                doomed.append(g)  # replaced by one pad box per finger below
            else:
                g.contype = gripper_bits
        elif body == _HAND_BODY and gtype == _G.mjGEOM_MESH:
            center, half = stock.geom_aabb[i][:3], stock.geom_aabb[i][3:]
            g.type = _G.mjGEOM_BOX
            g.meshname = ""
            g.size = half.copy()
            g.pos = stock.geom_pos[i] + _rotmat(stock.geom_quat[i]) @ center
            g.quat = stock.geom_quat[i].copy()
            g.contype = gripper_bits
        elif body in _ARM_MOVING + _ARM_BASE and gtype == _G.mjGEOM_MESH:
            _mesh_to_capsule(g, stock, i)
            g.contype, g.conaffinity = (ARM, 0) if body in _ARM_MOVING else (0, ARM)
        elif body == _PEDESTAL_BODY and gtype == _G.mjGEOM_CYLINDER:
            capsule_from_cylinder(g, i)
            g.conaffinity = ARM
        elif body in _INTERACTIVE_BODIES:
            if gtype == _G.mjGEOM_CYLINDER:
                if body.startswith("knob"):
                    continue  # the knob's flat disk is never touched; the bar (a box) is what the fingers twist
                capsule_from_cylinder(g, i)
            g.conaffinity = INTERACT
        elif body == _KETTLE_BODY:
            if gtype == _G.mjGEOM_CYLINDER:
                capsule_from_cylinder(g, i)  # the spout
            if gtype == _G.mjGEOM_BOX:
                kettle_boxes.append(i)  # rests on its corner spheres (below), not on box-box contacts
            g.contype = SUPPORT if gtype == _G.mjGEOM_CYLINDER else 0
            g.conaffinity = KETTLE
        elif body in support_bodies:
            if gtype == _G.mjGEOM_CYLINDER:
                continue  # decorative oven/counter handles
            if gtype == _G.mjGEOM_CAPSULE and not config.gripper_vs_furniture:
                continue  # the faucet above the sink, 1 m right of the stove: the kettle never gets there
            if (gtype == _G.mjGEOM_BOX and stock.geom_size[i][2] < _SUPPORT_MIN_HALF_HEIGHT
                    and not config.gripper_vs_furniture):
                continue  # trim slabs and rails inside the big volumes: the volumes' tops carry the kettle
            g.conaffinity = SUPPORT

    for finger in _FINGER_BODIES:
        b = stock.body(finger).id
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for i in range(stock.body_geomadr[b], stock.body_geomadr[b] + stock.body_geomnum[b]):
            if stock.geom_type[i] == _G.mjGEOM_CAPSULE and collides[i]:
                radius, half = stock.geom_size[i][:2]
                axis = _rotmat(stock.geom_quat[i])[:, 2]
                for end in (stock.geom_pos[i] + half * axis, stock.geom_pos[i] - half * axis):
                    lo, hi = np.minimum(lo, end - radius), np.maximum(hi, end + radius)
        pad = spec.body(finger).add_geom()
        pad.name = finger + "_pad"
        pad.type = _G.mjGEOM_BOX
        pad.pos, pad.size = (lo + hi) / 2, (hi - lo) / 2
        pad.contype, pad.conaffinity = gripper_bits, 0
        # The stock finger capsules' contact parameters (condim 4: torsional friction; max_condim may clamp it).
        pad.condim = 4
        pad.friction = np.array([1.0, 0.5, 0.0001])
        pad.solref = np.array([0.01, 1.0])
        pad.solimp = np.array([0.8, 0.9, 0.001, 0.5, 2.0])
        pad.margin = 0.0
        pad.group = 3
        pad.rgba = np.array([0.9, 0.2, 0.2, 0.0])
    for i in kettle_boxes:
        _add_corner_spheres(spec.body(_KETTLE_BODY), stock, i)
    for g in doomed:
        spec.delete(g)
    if config.max_condim is not None:
        for g in spec.geoms:
            g.condim = min(int(g.condim), config.max_condim)


def build_spec(config: KitchenModelConfig = KitchenModelConfig(), render: bool = False) -> mujoco.MjSpec:
    """The edited kitchen as an MjSpec (physics model, or the render model with every visual geom kept)."""
    stock = load_stock_model()
    spec = mujoco.MjSpec.from_file(str(scene_xml()))
    for b, sb in enumerate(spec.bodies):
        if sb.name != stock.body(b).name:
            raise RuntimeError("spec and compiled model disagree on body order")
        if b > 0 and stock.body_mass[b] > 0:
            sb.explicitinertial = True
            sb.mass = float(stock.body_mass[b])
            sb.ipos = stock.body_ipos[b].copy()
            sb.iquat = stock.body_iquat[b].copy()
            sb.inertia = stock.body_inertia[b].copy()
    _edit_collisions(spec, stock, config)
    if config.exclude_untouchable_links:
        _exclude_untouchable_links(spec)
    set_options(spec.option, config)
    if config.lean and not render:
        spec.compiler.fusestatic = True
        spec.compiler.discardvisual = True
    return spec


def _exclude_untouchable_links(spec: mujoco.MjSpec) -> None:
    for a, b in UNTOUCHABLE_LINK_PAIRS:
        spec.add_exclude(bodyname1=a, bodyname2=b)


def set_options(opt, config: KitchenModelConfig) -> None:
    """Solver options of `config` on an MjSpec's or MjModel's option struct."""
    opt.timestep = config.timestep
    opt.iterations = config.iterations
    opt.ls_iterations = config.ls_iterations
    opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[config.solver]
    opt.cone = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}[config.cone]


def build_model(config: KitchenModelConfig = KitchenModelConfig(), render: bool = False) -> mujoco.MjModel:
    """Compile the kitchen of `config.scene`. Same nq/nv/nu and joint order as the stock model.

    "stock": FrankaKitchen-v1's own model with `config`'s solver options (its physics model is also its render
    model). The stock options (0.002 s, NEWTON 100/50) are `KitchenModelConfig(scene="stock", timestep=0.002,
    iterations=100, ls_iterations=50)`."""
    if config.scene == "stock":
        if config.exclude_untouchable_links:
            spec = mujoco.MjSpec.from_file(str(scene_xml()))
            _exclude_untouchable_links(spec)
            model = spec.compile()
        else:
            model = load_stock_model()
        set_options(model.opt, config)
        return model
    model = build_spec(config, render=render).compile()
    stock = load_stock_model()
    if (model.nq, model.nv, model.nu) != (stock.nq, stock.nv, stock.nu):
        raise RuntimeError("edited model changed the state layout")
    return model


def geom_pairs(model: mujoco.MjModel) -> np.ndarray:
    """[P, 2] geom ids of the pairs MuJoCo may collide (its filters, as `mj_collision` applies them): contype /
    conaffinity match, the bodies welded to different bodies, not a body and its parent unless the parent is welded
    to the world, not excluded."""
    excluded = set(int(x) for x in model.exclude_signature)
    weld, parent = model.body_weldid, model.body_parentid
    out = []
    for i in range(model.ngeom):
        for j in range(i + 1, model.ngeom):
            bi, bj = model.geom_bodyid[i], model.geom_bodyid[j]
            wi, wj = weld[bi], weld[bj]
            if wi == wj or not ((model.geom_contype[i] & model.geom_conaffinity[j])
                                or (model.geom_contype[j] & model.geom_conaffinity[i])):
                continue
            if wi and wj and (weld[parent[wi]] == wj or weld[parent[wj]] == wi):
                continue
            if (int(min(bi, bj)) << 16) + int(max(bi, bj)) in excluded:
                continue
            out.append((i, j))
    return np.asarray(out, np.int64).reshape(-1, 2)


def candidate_pairs(model: mujoco.MjModel) -> list[tuple[str, str]]:
    """`geom_pairs` by body name."""
    return [(model.body(model.geom_bodyid[i]).name, model.body(model.geom_bodyid[j]).name)
            for i, j in geom_pairs(model)]
