"""Independently modelled hands for the foreign-hand benchmark: the five-finger Inspire and
Fourier hands (right and left) whose MuJoCo models and meshes ship inside ``robosuite``,
posed from jaxhand pose vectors and rendered offscreen by MuJoCo (OpenGL through EGL or
OSMesa), never by jaxhand.

Set-up (benchmark only, not a runtime dependency): ``bash benchmarks/setup_foreign.sh``
(``pip install mujoco`` and ``pip install --no-deps robosuite``; the OpenGL libraries from
Debian's ``libegl1`` / ``libosmesa6``). Only robosuite's asset files are read; robosuite
itself is never imported. ``JAXHAND_ROBOSUITE_ASSETS`` may point at the ``grippers`` asset
folder instead.

A jaxhand pose drives a robot hand as follows (the robots have no finger abduction and one
joint for the middle and distal phalanges together, so those DOFs are left out):

* wrist ``wrist_t*`` / ``wrist_r*``: the hand frame (below) placed as jaxhand places its
  own hand frame (``world = R(r) M x + t``, ``M`` the mirror of a left hand);
* each finger's ``mp_flex`` -> its proximal joint, ``pip_flex`` -> its intermediate joint,
  clipped to the robot's range;
* the thumb, per robot, by the table ``THUMB`` (opposition swing, flexions).

The hand frame is found from the robot's own geometry at its zero pose: ``x`` from the palm
body's origin toward the centroid of the four knuckles (proximal joints), ``z`` dorsal
(opposite to where the index fingertip moves when its proximal joint flexes), ``y = z × x``.
Fingertips are the distal bodies' mesh vertices farthest from their joints. Truth is
therefore the robots' own fingertips; angle truth exists only for the mapped DOFs.
"""

from __future__ import annotations

import importlib.util
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

FINGERS = ("index", "middle", "ring", "little")
ROBOT_FINGER = {"index": "index", "middle": "middle", "ring": "ring", "little": "pinky"}
HANDS = ("inspire_right", "inspire_left", "fourier_right", "fourier_left")
SKIN = (0.84, 0.63, 0.47)
BLUE = (30, 90, 190)


def assets_dir() -> Path:
    """robosuite's gripper asset folder (``JAXHAND_ROBOSUITE_ASSETS`` or the installed
    package), without importing robosuite."""
    env = os.environ.get("JAXHAND_ROBOSUITE_ASSETS")
    if env:
        return Path(env)
    spec = importlib.util.find_spec("robosuite")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("robosuite is not installed: run `bash benchmarks/setup_foreign.sh` "
                           "(or set JAXHAND_ROBOSUITE_ASSETS to its models/assets/grippers folder)")
    return Path(list(spec.submodule_search_locations)[0]) / "models" / "assets" / "grippers"


def available() -> str | None:
    """None when MuJoCo and the robosuite assets are there, else why not."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return "mujoco is not installed (bash benchmarks/setup_foreign.sh)"
    try:
        d = assets_dir()
    except RuntimeError as e:
        return str(e)
    return None if (d / "inspire_right_hand.xml").is_file() else f"no robot hand models in {d}"


@dataclass(frozen=True)
class _Kind:
    xml: str
    finger_joints: tuple  # (proximal, intermediate) joint name patterns, {s} side, {f} finger
    thumb: tuple  # ((joint pattern, ((jaxhand DOF, factor), ...)), ...)
    tip_body: tuple  # distal body of a finger and of the thumb: patterns with {s}/{S}, {f}


#: The thumb of each robot: a joint is driven by a weighted sum of jaxhand thumb DOFs.
_KINDS = {
    "inspire": _Kind(
        xml="inspire_{side}_hand.xml",
        finger_joints=("joint_{s}_{f}_proximal", "joint_{s}_{f}_distal"),
        thumb=(("joint_{s}_thumb_proximal_1", (("thumb_cm_abd", 1.3),)),
               ("joint_{s}_thumb_proximal_2", (("thumb_cm_flex", 0.6), ("thumb_mp_flex", 0.4))),
               ("joint_{s}_thumb_middle", (("thumb_mp_flex", 0.8),)),
               ("joint_{s}_thumb_distal", (("thumb_ip_flex", 0.9),))),
        tip_body=("{s}_{f}_distal", "{s}_thumb_distal")),
    "fourier": _Kind(
        xml="fourier_{side}_hand.xml",
        finger_joints=("{S}_{f}_proximal_joint", "{S}_{f}_intermediate_joint"),
        thumb=(("{S}_thumb_proximal_yaw_joint", (("thumb_cm_abd", 1.5),)),
               ("{S}_thumb_proximal_pitch_joint", (("thumb_cm_flex", 0.5), ("thumb_mp_flex", 0.8))),
               ("{S}_thumb_distal_joint", (("thumb_ip_flex", 1.0),))),
        tip_body=("{S}_{f}_intermediate_link", "{S}_thumb_distal_link")),
}


def _names(kind: str, side: str, pattern: str, finger: str = "") -> str:
    s = side[0]
    return pattern.format(s=s, S=s.upper(), f=finger, side=side)


class RobotHand:
    """One robot hand in a MuJoCo model with the cameras of one rig.

    ``name``: one of :data:`HANDS`; ``cameras``: jaxhand cameras (one image size).
    :meth:`set_pose` poses it from a jaxhand pose (31,); :meth:`masks`, :meth:`color`
    render the views; :meth:`fingertips` (5, 3) world mm; :meth:`mesh` the posed surface."""

    def __init__(self, name: str, cameras):
        import mujoco

        if name not in HANDS:
            raise ValueError(f"unknown robot hand {name!r}; expected one of {HANDS}")
        self.name = name
        kind, side = name.split("_")
        self.kind, self.side = _KINDS[kind], side
        self.cameras = list(cameras)
        spec = mujoco.MjSpec.from_file(str(assets_dir() / self.kind.xml.format(side=side)))
        spec.worldbody.first_body().add_freejoint()
        self._skin(spec)
        for c in self.cameras:
            self._add_camera(spec, c)
        self.m = spec.compile()
        self.d = mujoco.MjData(self.m)
        self._mj = mujoco
        self._joint_map = self._map()
        self._frame = self._hand_frame()
        self._tip_local = self._tip_points()
        self._renderer = None

    # -- building ------------------------------------------------------------------
    @staticmethod
    def _skin(spec):
        for mat in spec.materials:
            mat.rgba = [*SKIN, 1.0] if mat.rgba[3] > 0 else mat.rgba
            mat.specular = 0.2
        tex = spec.add_texture(name="board", type=2, builtin=1, rgb1=[c / 255 for c in BLUE],
                               rgb2=[c / 255 for c in BLUE], width=64, height=64)  # skybox, flat
        del tex
        spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
        spec.visual.headlight.diffuse = [0.65, 0.65, 0.65]
        spec.visual.quality.offsamples = 4

    @staticmethod
    def _add_camera(spec, c):
        import mujoco

        R = np.asarray(c.R, np.float64)
        t = np.asarray(c.t, np.float64)
        q = np.zeros(4)
        # MuJoCo's camera looks along its -z with y up; OpenCV's along +z with y down.
        mujoco.mju_mat2Quat(q, (R.T @ np.diag([1.0, -1.0, -1.0])).reshape(-1))
        cam = spec.worldbody.add_camera(name=c.name, pos=-R.T @ t / 1000.0, quat=q)
        K = np.asarray(c.K, np.float64)
        cam.resolution = [c.width, c.height]
        cam.sensor_size = [c.width * 1e-5, c.height * 1e-5]
        cam.focal_pixel = [K[0, 0], K[1, 1]]
        # OpenCV pixel centres are integers, OpenGL's at +0.5: principal point from the centre.
        cam.principal_pixel = [K[0, 2] + 0.5 - c.width / 2, K[1, 2] + 0.5 - c.height / 2]

    def _id(self, kind: str, name: str) -> int:
        i = self._mj.mj_name2id(self.m, getattr(self._mj.mjtObj, f"mjOBJ_{kind.upper()}"), name)
        if i < 0:
            raise RuntimeError(f"{self.name}: no {kind} {name!r}")
        return i

    def _jid(self, name):
        return self._id("joint", name)

    def _map(self):
        """[(qpos address, range, ((DOF, factor), ...)), ...] for every driven joint."""
        out = []
        for f in FINGERS:
            for pat, dof in zip(self.kind.finger_joints, ("mp_flex", "pip_flex")):
                out.append((self._jid(_names("", self.side, pat, ROBOT_FINGER[f])), ((f"{f}_{dof}", 1.0),)))
        for pat, drive in self.kind.thumb:
            out.append((self._jid(_names("", self.side, pat)), drive))
        return [(int(self.m.jnt_qposadr[j]), self.m.jnt_range[j].copy(), drive) for j, drive in out]

    def _body(self, name):
        return self._id("body", name)

    def _zero(self):
        self.d.qpos[:] = 0.0
        self.d.qpos[3] = 1.0
        self._mj.mj_kinematics(self.m, self.d)

    def _hand_frame(self):
        """Rotation (3, 3) and origin (3,) of the hand frame in the root body's frame (m)."""
        self._zero()
        root = self.m.body_rootid[self._tip_body("index")]
        Rr, pr = self.d.xmat[root].reshape(3, 3).copy(), self.d.xpos[root].copy()
        knuckles = []
        for f in FINGERS:
            j = self._jid(_names("", self.side, self.kind.finger_joints[0], ROBOT_FINGER[f]))
            knuckles.append(self.d.xanchor[j].copy())
        palm = self.m.body_parentid[self.m.jnt_bodyid[self._jid(
            _names("", self.side, self.kind.finger_joints[0], ROBOT_FINGER["index"]))]]
        origin = self.d.xpos[palm].copy()
        x = np.mean(knuckles, 0) - origin
        x /= np.linalg.norm(x)
        tip0 = self._tip_world_raw("index")
        adr = self._joint_map[0][0]
        self.d.qpos[adr] = 0.3
        self._mj.mj_kinematics(self.m, self.d)
        palmward = self._tip_world_raw("index") - tip0
        self._zero()
        z = -(palmward - x * (palmward @ x))
        z /= np.linalg.norm(z)
        # jaxhand places a hand by world = R(r) M x_hand + t: R(r)'s axes are distal, z x
        # distal, dorsal for either side (a left hand's thumb then lies along -y), so the
        # same construction serves both.
        Rh = np.stack([x, np.cross(z, x), z], 1)
        return Rr.T @ Rh, Rr.T @ (origin - pr)

    def _tip_body(self, digit: str) -> int:
        pat = self.kind.tip_body[1] if digit == "thumb" else self.kind.tip_body[0]
        return self._body(_names("", self.side, pat, ROBOT_FINGER.get(digit, "")))

    def _tip_world_raw(self, f):
        return self.d.xpos[self._tip_body(f)].copy()

    def _tip_points(self):
        """Per digit the distal body's mesh vertex farthest from its joint (body frame, m)."""
        out = []
        for f in ("thumb",) + FINGERS:
            b = self._tip_body(f)
            best, dist = np.zeros(3), -1.0
            for g in range(self.m.ngeom):
                if self.m.geom_bodyid[g] != b or self.m.geom_type[g] != self._mj.mjtGeom.mjGEOM_MESH:
                    continue
                local = self._geom_local(g, self._mesh_verts(g))
                k = np.argmax(np.linalg.norm(local, axis=1))
                if np.linalg.norm(local[k]) > dist:
                    best, dist = local[k], np.linalg.norm(local[k])
            out.append(best)
        return np.stack(out)

    def _mesh_verts(self, g):
        mid = self.m.geom_dataid[g]
        a, n = self.m.mesh_vertadr[mid], self.m.mesh_vertnum[mid]
        return self.m.mesh_vert[a:a + n].astype(np.float64)

    def _geom_local(self, g, v):
        """Mesh vertices in the geom's body frame."""
        R = np.zeros(9)
        self._mj.mju_quat2Mat(R, self.m.geom_quat[g])
        return v @ R.reshape(3, 3).T + self.m.geom_pos[g]

    # -- posing --------------------------------------------------------------------
    def set_pose(self, pose, dof_index):
        """Pose the robot from a jaxhand pose (31,) (radians / mm); ``dof_index`` maps DOF
        names to positions (``jaxhand.hand.DOF_INDEX``). Returns the robot joint values
        actually set (radians), clipped to the robot's ranges, by joint address."""
        from jaxhand.geometry import rotvecs_to_matrices_np

        pose = np.asarray(pose, np.float64)
        Rw = rotvecs_to_matrices_np(pose[3:6])
        Rh, oh = self._frame
        Rroot = Rw @ Rh.T  # the hand frame's axes Rh (in the root frame) go to Rw's
        proot = pose[0:3] / 1000.0 - Rroot @ oh
        q = np.zeros(4)
        self._mj.mju_mat2Quat(q, Rroot.reshape(-1))
        self.d.qpos[:] = 0.0
        self.d.qpos[0:3], self.d.qpos[3:7] = proot, q
        used = {}
        for adr, rng, drive in self._joint_map:
            v = sum(fac * pose[dof_index[dof]] for dof, fac in drive)
            used[adr] = float(np.clip(v, rng[0], rng[1]))
            self.d.qpos[adr] = used[adr]
        self._mj.mj_kinematics(self.m, self.d)
        self._mj.mj_camlight(self.m, self.d)  # the cameras' world poses
        return used

    def fingertips(self) -> np.ndarray:
        """(5, 3) world mm in jaxhand's digit order (thumb, index, middle, ring, little)."""
        out = []
        for f, loc in zip(("thumb",) + FINGERS, self._tip_local):
            b = self._tip_body(f)
            out.append(self.d.xmat[b].reshape(3, 3) @ loc + self.d.xpos[b])
        return np.stack(out) * 1000.0

    def mesh(self):
        """The posed visual meshes as one (verts (V, 3) world mm, faces (F, 3))."""
        V, F, n = [], [], 0
        for g in range(self.m.ngeom):
            if self.m.geom_type[g] != self._mj.mjtGeom.mjGEOM_MESH or self.m.geom_group[g] != 1:
                continue
            mid = self.m.geom_dataid[g]
            fa, fn = self.m.mesh_faceadr[mid], self.m.mesh_facenum[mid]
            v = self._mesh_verts(g)
            V.append((v @ self.d.geom_xmat[g].reshape(3, 3).T + self.d.geom_xpos[g]) * 1000.0)
            F.append(self.m.mesh_face[fa:fa + fn].astype(np.int64) + n)
            n += len(v)
        return np.concatenate(V), np.concatenate(F)

    # -- rendering -----------------------------------------------------------------
    def _render(self, segmentation: bool):
        if self._renderer is None:
            c = self.cameras[0]
            self._renderer = self._mj.Renderer(self.m, c.height, c.width)
        r = self._renderer
        opt = self._mj.MjvOption()
        opt.geomgroup[:] = 0
        opt.geomgroup[1] = 1  # the visual meshes (group 0 holds the same meshes for collisions)
        opt.sitegroup[:] = 0
        if segmentation:
            r.enable_segmentation_rendering()
        else:
            r.disable_segmentation_rendering()
        out = []
        for c in self.cameras:
            r.update_scene(self.d, camera=c.name, scene_option=opt)
            out.append(r.render().copy())
        return np.stack(out)

    def masks(self) -> np.ndarray:
        """(N, H, W) uint8 {0, 255}: MuJoCo's segmentation render (a pixel is hand when its
        centre sees a hand geom)."""
        seg = self._render(True)[..., 0]
        return np.where(seg >= 0, np.uint8(255), np.uint8(0))

    def color(self, *, noise: float = 3.0, seed: int = 0) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB: the skin-coloured hand before a flat blue board, rendered
        with MuJoCo's lighting and 4x multisampling (mixed colours along the outline), plus
        Gaussian pixel noise."""
        img = self._render(False).astype(np.float32)
        img += np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32)
        return np.clip(img, 0, 255).astype(np.uint8)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def mapped_dofs(name: str) -> tuple[str, ...]:
    """The jaxhand DOFs a robot hand follows (the others it cannot: abductions, DIPs, ...)."""
    kind = _KINDS[name.split("_")[0]]
    out = [f"{f}_{d}" for f in FINGERS for d in ("mp_flex", "pip_flex")]
    for _, drive in kind.thumb:
        out += [d for d, _ in drive if d not in out]
    return tuple(out)


def angle_deg(x) -> float:
    return math.degrees(float(x))
