"""The cases of the foreign-hand benchmark, written as ordinary capture folders.

A case is one hand (a procedural hand of :mod:`procedural_hands` or a robot hand of
:mod:`robot_hands`), one image kind (``masks`` or blue-board ``color``), one rig
(``4view``, ``3view``) and the poses below, at a global pose of its own (the wrist turned
and moved from the default scene's base by a seeded amount), so that a fit has to find the
hand's position, orientation and side by itself. Each case is a capture folder whose
frames are the poses and whose ``truth.json`` holds the fingertips (the hand's own) and the
commanded pose.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxhand.camera import rig
from jaxhand.capture import read_capture, write_capture
from jaxhand.geometry import matrix_to_rotvec, rotvecs_to_matrices_np
from jaxhand.hand import DOF_INDEX, FINGERS, TIP_NAMES
from jaxhand.sim import base_pose, named_pose, random_poses
from jaxhand.truth import POSE_UNITS, pose_to_dict

import procedural_hands as PH
import robot_hands as RH

#: The poses of every case: the open hand first (the calibration frame).
POSES = ("open", "mp10", "mp30", "fist", "pinch", "random0", "random1")
FIST = {f"{f}_{j}": v for f in ("index", "middle", "ring", "little")
        for j, v in (("mp_flex", 85.0), ("pip_flex", 75.0), ("dip_flex", 50.0))}
FIST.update(thumb_cm_abd=35.0, thumb_cm_flex=25.0, thumb_mp_flex=40.0, thumb_ip_flex=40.0)


@dataclass(frozen=True)
class Case:
    hand: str  # "procedural<seed>-<side>" or a robot hand name
    kind: str  # "masks" or "color"
    rig: str  # "4view" or "3view"

    @property
    def name(self) -> str:
        return f"{self.hand}_{self.kind}_{self.rig}"

    @property
    def side(self) -> str:
        return "left" if "left" in self.hand else "right"

    @property
    def robot(self) -> bool:
        return not self.hand.startswith("procedural")


def pose_of(name: str, seed: int) -> np.ndarray:
    """The commanded pose (31,) of a named benchmark pose at the default base."""
    if name == "open":
        p = base_pose()
        p[DOF_INDEX["index_mp_abd"]], p[DOF_INDEX["little_mp_abd"]] = math.radians(6), math.radians(-8)
        p[DOF_INDEX["thumb_cm_abd"]] = math.radians(15)
        return p
    if name == "mp10":
        return _with(pose_of("open", seed), index_mp_flex=10.0)
    if name == "mp30":
        return _with(pose_of("open", seed), index_mp_flex=30.0)
    if name == "fist":
        return _with(base_pose(), **FIST)
    if name == "pinch":
        return named_pose("pinch")
    if name.startswith("random"):
        return random_poses(1, seed=1000 * seed + int(name[6:]), spread=0.6)[0]
    raise ValueError(f"unknown benchmark pose {name!r}")


def _with(p, **deg):
    p = np.array(p, np.float32)
    for k, v in deg.items():
        p[DOF_INDEX[k]] = math.radians(v)
    return p


def global_pose(pose, seed: int, *, turn_deg: float = 35.0, move_mm: float = 25.0) -> np.ndarray:
    """``pose`` with its wrist turned about a seeded axis by up to ``turn_deg`` and moved by
    up to ``move_mm`` (the same for every frame of a case: one hand, one place)."""
    rng = np.random.default_rng(seed)
    ax = rng.normal(size=3)
    ax *= math.radians(rng.uniform(0.5, 1.0) * turn_deg) / np.linalg.norm(ax)
    out = np.array(pose, np.float64)
    R = rotvecs_to_matrices_np(ax) @ rotvecs_to_matrices_np(out[3:6])
    out[3:6] = matrix_to_rotvec(R)
    out[0:3] += rng.uniform(-move_mm, move_mm, 3)
    return out.astype(np.float32)


def procedural_hand(name: str):
    """``(hand, seed, side)`` of a ``procedural<seed>-<right|left>`` name (``ValueError``
    for another)."""
    seed, side = name[len("procedural"):].split("-")
    return PH.ProceduralHand(PH.sample_shape(int(seed), side)), int(seed), side


def _procedural(case: Case):
    return procedural_hand(case.hand)[:2]


class Foreign:
    """One foreign hand behind one interface: ``name``, ``side``, ``masks(pose)``,
    ``tips(pose)`` (5, 3) world mm; ``lengths`` the digit lengths (mm) and ``joints(pose)``
    the knuckles and the thumb's CM (5, 3) world mm (index..little, thumb) where known
    (procedural hands), else ``None``; ``close()`` frees a robot hand's renderer. A name
    that is neither a procedural nor a robot hand's raises ``ValueError``."""

    def __init__(self, name: str, cams):
        self.name, self.cams = name, cams
        if name.startswith("procedural"):
            self.hand, _, self.side = procedural_hand(name)
            self.robot = None
            self.lengths = self.hand.true_lengths()
        else:
            self.robot = RH.RobotHand(name, cams)
            self.side, self.lengths = self.robot.side, None

    def masks(self, pose):
        if self.robot is None:
            return self.hand.masks(pose, self.cams)
        self.robot.set_pose(pose, DOF_INDEX)
        return self.robot.masks()

    def tips(self, pose):
        if self.robot is None:
            return self.hand.fingertips(pose)
        self.robot.set_pose(pose, DOF_INDEX)
        return self.robot.fingertips()

    def joints(self, pose):
        """At an open pose (no CM flexion): the knuckles and the thumb's CM, world mm."""
        if self.robot is not None:
            return None
        s = self.hand.shape
        A = rotvecs_to_matrices_np(np.asarray(pose[3:6], np.float64)) @ np.diag([1.0, -1.0 if self.side == "left"
                                                                               else 1.0, 1.0])
        pts = np.stack([s.mp[f] for f in FINGERS] + [s.thumb_cm])
        return pts @ A.T + np.asarray(pose[:3], np.float64)

    def close(self):
        if self.robot is not None:
            self.robot.close()


def render_case(case: Case, poses=POSES):
    """``(frames {pose: images}, truth doc)`` of a case."""
    cams = rig(case.rig)
    seed = zlib.crc32(case.hand.encode()) % 10_000 if case.robot else _procedural(case)[1]
    frames, truth = {}, {}
    robot = RH.RobotHand(case.hand, cams) if case.robot else None
    hand = None if case.robot else _procedural(case)[0]
    try:
        for k, name in enumerate(poses):
            p = global_pose(pose_of(name, seed), seed)
            if robot is not None:
                robot.set_pose(p, DOF_INDEX)
                imgs = robot.masks() if case.kind == "masks" else robot.color(seed=k)
                tips = robot.fingertips()
            else:
                imgs = hand.masks(p, cams) if case.kind == "masks" else hand.color(p, cams, seed=k)
                tips = hand.fingertips(p)
            frames[name] = imgs
            truth[name] = {"pose": pose_to_dict(np.asarray(p, np.float64)),
                           "fingertips_mm": {n: [round(float(x), 3) for x in tips[i]] for i, n in enumerate(TIP_NAMES)}}
    finally:
        if robot is not None:
            robot.close()
    return frames, {"pose_units": dict(POSE_UNITS), "frames": truth,
                    "meta": {"hand": case.hand, "side": case.side, "kind": case.kind}}


def write_case(case: Case, root, poses=POSES, *, force: bool = False) -> Path:
    """The capture folder of ``case`` under ``root`` (written once; reused after)."""
    path = Path(root) / case.name
    if path.is_dir() and not force:
        try:
            cap = read_capture(path)
            if list(cap.frames) == sorted(poses, key=list(poses).index) or set(cap.frames) == set(poses):
                return path
        except Exception:  # a half-written or stale case: write it again
            pass
    frames, truth = render_case(case, poses)
    write_capture(path, rig(case.rig), frames, truth=truth)
    return path
