"""Any serial arm from its URDF: the chain between two links, and its standard DH model.

:class:`UrdfChain` is the URDF's kinematics between a base link and a tip link (Pinocchio; every joint off
the path held at zero), with the path's revolute joints and their limits. :func:`dh_from_chain` writes that
chain as ``base * T_0(q_0) ... T_{n-1}(q_{n-1}) * tool`` with standard DH links (:mod:`common.dh`), from the
joint axes at the zero configuration: frame ``i``'s z is joint ``i``'s axis, its x the common normal from
the previous axis, its origin where that normal meets the axis. Where two consecutive axes are parallel
the normal is not unique and the one through the previous frame's origin is taken (``d = 0``); where they
intersect, ``a = 0`` and x is their cross product. The last DH frame keeps the last axis (``alpha = 0``)
with x towards the tip; ``tool`` is what remains to the tip link. The result is exact (checked against
Pinocchio at random configurations); which of its parameters the data can tell apart is another matter
(:mod:`common.identifiability`).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh
from common.rotations import matrix_from_rpy, rpy_from_matrix

Array = NDArray[np.float64]
PARALLEL = 1e-9  # |z_i x z_j| below this: parallel axes
ON_AXIS = 1e-12  # a distance (m) below this: a point on the axis


def origin_matrix(el: ET.Element | None) -> Array:
    """A URDF ``<origin xyz rpy>`` element as a 4x4 transform (the identity where there is none)."""
    t = np.eye(4)
    if el is None:
        return t
    t[:3, :3] = matrix_from_rpy([float(v) for v in el.get("rpy", "0 0 0").split()])
    t[:3, 3] = [float(v) for v in el.get("xyz", "0 0 0").split()]
    return t


def set_origin(parent: ET.Element, t: Array) -> None:
    """Write ``t`` as ``parent``'s ``<origin>`` (made where missing), exactly: each number's shortest repr."""
    el = parent.find("origin")
    if el is None:
        el = ET.SubElement(parent, "origin")
    el.set("xyz", " ".join(repr(float(v)) for v in t[:3, 3]))
    el.set("rpy", " ".join(repr(float(v)) for v in rpy_from_matrix(t[:3, :3])))


@dataclass(frozen=True, eq=False)
class ChainSpec:
    """Where an arm runs in its URDF: from ``base_link`` to ``tip_link`` with the joints in ``hold`` kept at zero,
    observed at ``tool`` on the tip link (a 4x4, or None). A description gives one (:meth:`of`), so every chain
    made from it, of the nominal URDF, a worn one or an exported one, has the same tool."""

    base_link: str
    tip_link: str
    hold: tuple[str, ...] = ()
    tool: Array | None = None

    @classmethod
    def of(cls, description: Mapping[str, Any]) -> ChainSpec:
        """The chain of a loaded description (common.description.load_description)."""
        d = description
        return cls(str(d["base_link"]), str(d["tip_link"]), tuple(d["hold"]), d["tool"])

    def chain(self, urdf: Path) -> UrdfChain:
        """This chain in ``urdf`` (the description's own URDF, or one made from it)."""
        return UrdfChain(urdf, self.base_link, self.tip_link, self.hold, self.tool)


class UrdfChain:
    """The URDF's kinematics from ``base_link`` to the observed frame, ``tip_link`` moved by ``tool`` (a fixed
    transform, default none), with Pinocchio; revolute joints only; the joints named in ``hold`` (an iCub's
    torso) stay at zero with every joint off the path."""

    def __init__(
        self, urdf: Path, base_link: str, tip_link: str, hold: tuple[str, ...] = (), tool: Array | None = None
    ) -> None:
        import pinocchio as pin  # only the robot description needs it

        self._pin = pin
        self.urdf = Path(urdf)
        try:
            self.model = pin.buildModelFromUrdf(str(self.urdf))
        except (OSError, RuntimeError, ValueError) as exc:
            raise ValueError(f"cannot read the URDF {self.urdf}: {str(exc).splitlines()[0][:120]}") from None
        self.data = self.model.createData()
        for link in (base_link, tip_link):
            if not self.model.existFrame(link):
                raise ValueError(f"link {link!r} is not in {self.urdf.name}")
        self.base_id, self.tip_id = self.model.getFrameId(base_link), self.model.getFrameId(tip_link)
        self.base_link, self.tip_link = base_link, tip_link
        self.tool = np.eye(4) if tool is None else np.asarray(tool, dtype=float).reshape(4, 4)
        # The joints from the tip up to (not including) the joint that carries the base link.
        stop = self.model.frames[self.base_id].parentJoint
        path, j = [], self.model.frames[self.tip_id].parentJoint
        while j != stop:
            if j == 0:
                raise ValueError(f"{tip_link!r} does not hang below {base_link!r} in {self.urdf.name}")
            path.append(j)
            j = self.model.parents[j]
        path.reverse()
        unknown = set(hold) - {self.model.names[j] for j in path}
        if unknown:
            raise ValueError(f"joints to hold {sorted(unknown)} are not between {base_link!r} and {tip_link!r}")
        path = [j for j in path if self.model.names[j] not in hold]
        for j in path:
            joint = self.model.joints[j]
            kind = joint.shortname()
            if joint.nq != 1 or not kind.startswith("JointModelR"):
                raise ValueError(f"joint {self.model.names[j]!r} is {kind}: only revolute joints are supported")
        if not path:
            raise ValueError(f"no joint between {base_link!r} and {tip_link!r}")
        self.joint_ids = path
        self.joint_names = tuple(self.model.names[j] for j in path)
        self.q_index = np.array([self.model.joints[j].idx_q for j in path])
        self.lower = np.asarray(self.model.lowerPositionLimit[self.q_index], dtype=float).copy()
        self.upper = np.asarray(self.model.upperPositionLimit[self.q_index], dtype=float).copy()
        if not (np.all(np.isfinite(self.lower)) and np.all(self.lower < self.upper)):
            raise ValueError(f"{self.urdf.name}: the chain's joint limits are not finite and ordered")

    @property
    def n_joints(self) -> int:
        return len(self.joint_ids)

    def _placements(self, q_arm: Array) -> tuple[Array, Array]:
        q = self._pin.neutral(self.model)
        q[self.q_index] = q_arm
        self._pin.forwardKinematics(self.model, self.data, q)
        self._pin.updateFramePlacements(self.model, self.data)
        return self.data.oMf[self.base_id].homogeneous.copy(), self.data.oMf[self.tip_id].homogeneous @ self.tool

    def fk(self, q_arm: Array) -> Array:
        """Poses ``(N, 4, 4)`` of the observed frame in the base link's frame for the chain's joints ``(N, n)``."""
        q_arm = np.atleast_2d(np.asarray(q_arm, dtype=float))
        out = np.empty((len(q_arm), 4, 4))
        for k, qa in enumerate(q_arm):
            base, tip = self._placements(qa)
            out[k] = np.linalg.inv(base) @ tip
        return out

    def axes(self) -> tuple[Array, Array, Array]:
        """At the zero configuration, in the base link's frame: a point on each joint's axis ``(n, 3)``, the
        axis directions ``(n, 3)`` (the sense of positive rotation) and the tip's pose ``(4, 4)``."""
        base, tip = self._placements(np.zeros(self.n_joints))
        inv = np.linalg.inv(base)
        points, dirs = np.empty((self.n_joints, 3)), np.empty((self.n_joints, 3))
        for k, j in enumerate(self.joint_ids):
            placed = inv @ self.data.oMi[j].homogeneous
            points[k] = placed[:3, 3]  # a revolute joint's frame sits on its axis
            # the axis: the angular part of the joint's motion subspace (in its own frame), turned into ours
            axis = placed[:3, :3] @ np.asarray(self.data.joints[j].S, dtype=float).reshape(6)[3:]
            dirs[k] = axis / np.linalg.norm(axis)
        return points, dirs, inv @ tip


@dataclass(frozen=True)
class DHChain:
    """A chain written as standard DH: ``base`` (base link -> frame 0), the flat DH state, ``tool``."""

    base: Array
    x: Array
    tool: Array


def _frame(origin: Array, z: Array, x: Array) -> Array:
    t = np.eye(4)
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, np.cross(z, x), z, origin
    return t


def _any_perpendicular(z: Array) -> Array:
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    v = np.cross(z, helper)
    return np.asarray(v / np.linalg.norm(v), dtype=float)


def _common_normal(p0: Array, z0: Array, p1: Array, z1: Array) -> tuple[Array, Array, Array]:
    """Feet of the common normal on line 0 and line 1, and its unit direction (from 0 to 1; a
    perpendicular of both where the lines meet). Parallel lines: the normal through ``p0``."""
    cross = np.cross(z0, z1)
    w = p1 - p0
    if np.linalg.norm(cross) < PARALLEL:
        foot0 = p0
        foot1 = p1 - ((p1 - p0) @ z1) * z1
        d = foot1 - foot0
        dist = np.linalg.norm(d)
        return foot0, foot1, (d / dist if dist > ON_AXIS else _any_perpendicular(z0))
    # closest points of two skew lines
    a, b, c = z0 @ z0, z0 @ z1, z1 @ z1
    d_, e = z0 @ w, z1 @ w
    den = a * c - b * b
    s = (d_ * c - b * e) / den
    t = (d_ * b - a * e) / den
    foot0, foot1 = p0 + s * z0, p1 + t * z1
    d = foot1 - foot0
    dist = np.linalg.norm(d)
    return foot0, foot1, (d / dist if dist > ON_AXIS else cross / np.linalg.norm(cross))


def _link(frame: Array, nxt: Array) -> Array:
    """The DH parameters ``(a, d, alpha, offset)`` that take frame ``frame`` to ``nxt`` at ``q = 0`` (their
    x axes must meet at right angles to both z's: the construction of :func:`dh_from_chain` ensures it)."""
    z0, x0, o0 = frame[:3, 2], frame[:3, 0], frame[:3, 3]
    x1, z1, o1 = nxt[:3, 0], nxt[:3, 2], nxt[:3, 3]
    offset = np.arctan2(np.cross(x0, x1) @ z0, x0 @ x1)
    d = (o1 - o0) @ z0
    a = (o1 - o0) @ x1
    alpha = np.arctan2(np.cross(z0, z1) @ x1, z0 @ z1)
    return np.array([a, d, alpha, offset])


def dh_from_chain(chain: UrdfChain, n_check: int = 200, seed: int = 0) -> DHChain:
    """The exact standard-DH form of ``chain`` (see the module's doc), checked against Pinocchio."""
    points, dirs, tip = chain.axes()
    n = chain.n_joints
    frames = []
    # Frame 0 on axis 0, x along the normal to axis 1 (or any perpendicular): the base transform holds it.
    if n > 1:
        foot0, _, normal = _common_normal(points[0], dirs[0], points[1], dirs[1])
    else:
        foot0, normal = points[0], _any_perpendicular(dirs[0])
    frames.append(_frame(foot0, dirs[0], normal))
    for i in range(n - 1):
        prev = frames[-1]
        # (parallel axes: the normal through this frame's origin, so d_i = 0)
        _, foot_next, normal = _common_normal(prev[:3, 3], dirs[i], points[i + 1], dirs[i + 1])
        if (
            np.linalg.norm(foot_next - prev[:3, 3]) < ON_AXIS
            and np.linalg.norm(np.cross(dirs[i], dirs[i + 1])) < PARALLEL
        ):
            normal = prev[:3, 0]  # the same line: x stays
        frames.append(_frame(foot_next, dirs[i + 1], normal))
    # The last DH frame: the last axis kept, x towards the tip's origin (or the tip's own x on the axis).
    last = frames[-1]
    z = dirs[-1]
    rel = tip[:3, 3] - last[:3, 3]
    radial = rel - (rel @ z) * z
    along = last[:3, 3] + (rel @ z) * z
    if np.linalg.norm(radial) > ON_AXIS:
        x_end = radial / np.linalg.norm(radial)
    else:
        x_end = tip[:3, 0] if np.linalg.norm(np.cross(tip[:3, 0], z)) > PARALLEL else _any_perpendicular(z)
    frames.append(_frame(along, z, x_end))
    x = np.concatenate([_link(frames[i], frames[i + 1]) for i in range(n)])
    base = frames[0]
    end = dh.forward_kinematics(np.zeros((1, n)), x, base)[0]
    tool = np.linalg.inv(end) @ tip
    out = DHChain(base, x, tool)
    q = chain.lower + np.random.default_rng(seed).random((n_check, n)) * (chain.upper - chain.lower)
    ours, theirs = dh.forward_kinematics(q, x, base, tool), chain.fk(q)
    pos = float(np.abs(ours[:, :3, 3] - theirs[:, :3, 3]).max())
    rot = float(np.abs(ours[:, :3, :3] - theirs[:, :3, :3]).max())
    if pos > 1e-9 or rot > 1e-9:
        raise ValueError(f"the DH form of {chain.urdf.name} is {pos:.2g} m / {rot:.2g} off Pinocchio")
    return out
