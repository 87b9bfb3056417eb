"""Whether the robot's own body hides a hand marker from an eye: its link meshes, posed by its kinematics.

The robot knows its own shape (the URDF's visual meshes) and roughly where its links are (its nominal or
estimated kinematics), so it can predict what its forearm hides before it moves. On the iCub the forearm
hides the palm's marker in most views of the middle of the visibility range (rendered Random stereo runs,
worn arms: 572 of 696 views predicted 0.2-0.6 had the palm less than 90 % shown, the forearm in front of
it in 537; 143 of the 572 found against 116 of the 124 in plain view), which a detection table over the
marker's view angle and direction can only average over: its middle bins were 0.1-0.15 off.

An :class:`Occluder` is one link's triangles in its own frame and the joints between it and the hand frame
(the markers' frame), so that its pose follows from the hand pose and the last joint angles alone:
``T_root_link = T_root_hand inv(T_link_hand(q))``. :func:`hidden_fraction` casts segments from each eye to
a grid of points on the marker and counts those a triangle cuts (:func:`segments_blocked`, compiled).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cache, cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from common.urdf_chain import origin_matrix
from common.urdf_meshes import mesh_file, y_up_collada

Array = NDArray[np.float64]
GRID = 3  # sample points per marker side: GRID^2 segments per marker and eye
PITCH = 0.002  # m, the occupancy grid's cell
# A Y-up COLLADA mesh as the renderer loads it: +90 deg about x (components.simulator.scene does the same).
Y_UP_TURN = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
# Cells past the grid's own margin within which a marker's line of sight counts as passing near the link: a
# marker the forearm's edge crosses is often still found, with its corners cut (its pose off by a millimetre).
NEAR_CELLS = 5
END_MARGIN = 0.003  # m of each segment next to the marker that is not tested (the hand's own surface)
# The grown grid reaches ~(2 + NEAR_CELLS) cells from the mesh, and a marker sits a few millimetres from the
# forearm's: its own end of each segment would always be "near". So the near test skips as much more of it.
NEAR_END_MARGIN = END_MARGIN + (2 + NEAR_CELLS) * PITCH


@dataclass(frozen=True)
class Occluder:
    """A link that can hide the markers: ``triangles`` ``(T, 3, 3)`` in the link's frame, and the path to
    the hand frame as ``(origin (4, 4), axis (3,), joint index or -1 for a fixed joint)`` steps."""

    link: str
    triangles: Array
    steps: tuple[tuple[Array, Array, int], ...]

    def __post_init__(self) -> None:
        if self.triangles.ndim != 3 or self.triangles.shape[1:] != (3, 3) or not len(self.triangles):
            raise ValueError(f"occluder {self.link!r}: triangles must be (T, 3, 3) with T > 0")

    @cached_property
    def voxels(self) -> Voxels:
        """The triangles as a solid occupancy grid (:func:`voxelise`): what :func:`hidden_fraction` steps through."""
        return voxelise(self.triangles)

    @cached_property
    def near_voxels(self) -> Voxels:
        """The grid grown by :data:`NEAR_CELLS` more cells: what passes near the link (``near=True``)."""
        return voxelise(self.triangles, grow=1 + NEAR_CELLS)

    def link_from_hand(self, q: Array) -> Array:
        """``T_link_hand`` ``(N, 4, 4)`` at joint vectors ``q`` ``(N, n)`` (the hand frame in the link's)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        t = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
        for origin, axis, index in self.steps:
            t = t @ origin
            if index >= 0:
                t = t @ _turn(axis, q[:, index])
        return t


def _turn(axis: Array, angle: Array) -> Array:
    """Rotations ``(N, 4, 4)`` by ``angle`` ``(N,)`` about the unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    out = np.broadcast_to(np.eye(4), (len(angle), 4, 4)).copy()
    out[:, :3, :3] = np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)
    return out


def load_occluder(urdf: Path, link: str, hand_link: str, joints: tuple[str, ...]) -> Occluder:
    """``link``'s visual mesh, posed as the renderer poses it (a Y-up COLLADA file turned to Z up), and the
    URDF path from it to ``hand_link``; the path's revolute joints must be ``joints``' entries (a joint's
    index is its position there, the column of ``q`` it turns with)."""
    import trimesh

    root = ET.parse(urdf).getroot()
    el = root.find(f"link[@name='{link}']")
    mesh_el = None if el is None else el.find("visual/geometry/mesh")
    if el is None or mesh_el is None:
        raise ValueError(f"link {link!r} has no visual mesh in {urdf}")
    path_ = mesh_file(str(mesh_el.get("filename", "")), urdf)
    if not path_.is_file():
        raise ValueError(f"link {link!r}: mesh {path_} not found")
    visual_origin = origin_matrix(el.find("visual/origin"))
    if y_up_collada(path_):
        visual_origin = visual_origin @ Y_UP_TURN
    mesh: Any = trimesh.load(str(path_), force="mesh")  # a Trimesh (force="mesh" joins a scene's parts)
    scale = [float(v) for v in str(mesh_el.get("scale", "1 1 1")).split()]
    vertices = (np.asarray(mesh.vertices, dtype=float) * scale) @ visual_origin[:3, :3].T + visual_origin[:3, 3]
    triangles = vertices[np.asarray(mesh.faces)]
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}  # type: ignore[union-attr]
    path: list[tuple[Array, Array, int]] = []
    at = hand_link
    while at != link:
        joint = by_child.get(at)
        if joint is None:
            raise ValueError(f"{hand_link!r} does not hang from {link!r} in {urdf}")
        name, kind = str(joint.get("name")), str(joint.get("type"))
        axis_el = joint.find("axis")
        axis = np.array([float(v) for v in (axis_el.get("xyz", "1 0 0") if axis_el is not None else "1 0 0").split()])
        if kind not in ("fixed", "revolute", "continuous"):
            raise ValueError(f"joint {name!r} ({kind}) between {link!r} and {hand_link!r}: not a turn")
        index = -1 if kind == "fixed" else (joints.index(name) if name in joints else -2)
        if index == -2:
            raise ValueError(f"joint {name!r} between {link!r} and {hand_link!r} is not one of the arm's")
        path.append((origin_matrix(joint.find("origin")), axis, index))
        at = str(joint.find("parent").get("link"))  # type: ignore[union-attr]
    return Occluder(link, triangles, tuple(reversed(path)))


@cache
def icub_forearm() -> Occluder:
    """The iCub's right forearm as its nominal URDF has it (the mesh that hides the palm's marker)."""
    from common.robots import RIGHT_ARM_JOINTS
    from common.urdf_dh import HAND_FRAME, icub_urdf_path

    return load_occluder(icub_urdf_path(), "r_forearm", HAND_FRAME, RIGHT_ARM_JOINTS)


@cache
def marker_grid(length: float, grid: int = GRID) -> Array:
    """``(grid^2, 3)`` points over a marker's black square (side ``length``), in the marker frame; inset by
    half a cell so that the grid stands for the square's area."""
    s = (np.arange(grid) + 0.5) / grid * length - length / 2
    u, v = np.meshgrid(s, s)
    out = np.stack([u.ravel(), v.ravel(), np.zeros(grid * grid)], axis=1)
    out.flags.writeable = False  # cached: shared by every caller
    return out


def hidden_fraction(
    occluder: Occluder,
    hand_poses: Array,
    q: Array,
    eyes: Array,
    t_hand_markers: Array,
    length: float,
    exact: bool = False,
    near: bool = False,
) -> Array:
    """Per pose, eye and marker, the share of the marker's grid points the occluder hides ``(N, E, M)``.

    ``hand_poses`` ``(N, 4, 4)`` (hand -> root), ``q`` ``(N, n)`` the joints they were computed at, ``eyes``
    ``(N, E, 3)`` where each eye will be (root frame); ``t_hand_markers`` ``(M, 4, 4)`` the markers in the
    hand frame. ``exact``: against the triangles themselves (the reference the occupancy grid is tested
    against; ~20x slower), else through the grid (:attr:`Occluder.voxels`); ``near``: through the grown grid
    (:attr:`Occluder.near_voxels`), the share whose line of sight passes within about a centimetre of it
    farther than :data:`NEAR_END_MARGIN` from the marker."""
    starts, ends, shape = _segments(occluder, hand_poses, q, eyes, t_hand_markers, length)
    if exact:
        tri = np.ascontiguousarray(occluder.triangles)
        lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
        blocked = segments_blocked(starts, ends, tri, lo, hi, END_MARGIN)
    else:
        blocked = _through(occluder.near_voxels if near else occluder.voxels, starts, ends, near)
    return blocked.reshape(shape).mean(axis=3)


def hidden_and_near(
    occluder: Occluder, hand_poses: Array, q: Array, eyes: Array, t_hand_markers: Array, length: float
) -> tuple[Array, Array]:
    """:func:`hidden_fraction` through the grid and with ``near=True``, the segments computed once."""
    starts, ends, shape = _segments(occluder, hand_poses, q, eyes, t_hand_markers, length)
    hidden = _through(occluder.voxels, starts, ends, False).reshape(shape).mean(axis=3)
    return hidden, _through(occluder.near_voxels, starts, ends, True).reshape(shape).mean(axis=3)


def _through(vox: Voxels, starts: Array, ends: Array, near: bool) -> NDArray[np.bool_]:
    margin = NEAR_END_MARGIN if near else END_MARGIN
    return segments_through_voxels(starts, ends, vox.solid, vox.origin, vox.pitch, margin)


def _segments(
    occluder: Occluder, hand_poses: Array, q: Array, eyes: Array, t_hand_markers: Array, length: float
) -> tuple[Array, Array, tuple[int, int, int, int]]:
    """The segments from each eye to each marker's grid points in the occluder's frame, flat ``(S, 3)``
    starts and ends, and their shape ``(N, E, M, G)``."""
    link_hand = occluder.link_from_hand(q)
    # T_link_root = T_link_hand T_hand_root: the eyes in the link's frame (N, E, 3)
    link_root = link_hand @ np.linalg.inv(hand_poses)
    eye_l = np.einsum("nij,nej->nei", link_root[:, :3, :3], eyes) + link_root[:, None, :3, 3]
    # each marker's grid in the link frame (N, M, G, 3)
    markers = np.asarray(t_hand_markers, dtype=float).reshape(-1, 4, 4)
    pts = marker_grid(length)
    local = np.einsum("mij,gj->mgi", markers[:, :3, :3], pts) + markers[:, None, :3, 3]  # hand frame (M, G, 3)
    grid = np.einsum("nij,mgj->nmgi", link_hand[:, :3, :3], local) + link_hand[:, None, None, :3, 3]
    n, e, m, g = len(hand_poses), eyes.shape[1], len(markers), len(pts)
    starts = np.ascontiguousarray(np.broadcast_to(eye_l[:, :, None, None, :], (n, e, m, g, 3)).reshape(-1, 3))
    ends = np.ascontiguousarray(np.broadcast_to(grid[:, None], (n, e, m, g, 3)).reshape(-1, 3))
    return starts, ends, (n, e, m, g)


@dataclass(frozen=True)
class Voxels:
    """A solid occupancy grid of a mesh: ``solid[i, j, k]`` is the cell ``origin + pitch (i, j, k)``
    (its lower corner)."""

    solid: NDArray[np.bool_]
    origin: Array
    pitch: float


def voxelise(triangles: Array, pitch: float = PITCH, grow: int = 1) -> Voxels:
    """The cells the triangles touch (points sampled on each triangle at a third of the pitch), grown by
    one cell so that a segment stepped at half the pitch cannot pass between them, with the enclosed cells
    filled: a solid a cell larger than the mesh all round (2 mm: below what the wear moves the forearm)."""
    from scipy import ndimage

    lo = triangles.reshape(-1, 3).min(0) - (grow + 1) * pitch
    hi = triangles.reshape(-1, 3).max(0) + (grow + 1) * pitch
    shape = np.ceil((hi - lo) / pitch).astype(int) + 1
    solid = np.zeros(tuple(shape), dtype=bool)
    for tri in triangles:
        edge = max(np.linalg.norm(tri[1] - tri[0]), np.linalg.norm(tri[2] - tri[0]), np.linalg.norm(tri[2] - tri[1]))
        k = max(1, int(np.ceil(3 * edge / pitch)))
        a, b = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
        keep = a + b <= k
        w1, w2 = a[keep] / k, b[keep] / k
        pts = tri[0] + np.outer(w1, tri[1] - tri[0]) + np.outer(w2, tri[2] - tri[0])
        idx = np.floor((pts - lo) / pitch).astype(int)
        solid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    cube = np.ones((3, 3, 3), dtype=bool)
    solid = ndimage.binary_fill_holes(ndimage.binary_dilation(solid, structure=cube, iterations=grow))
    return Voxels(np.ascontiguousarray(solid), lo, pitch)


@njit(cache=True)
def segments_through_voxels(
    starts: Array, ends: Array, solid: NDArray[np.bool_], origin: Array, pitch: float, margin: float
) -> NDArray[np.bool_]:
    """Whether each segment ``starts[i] -> ends[i]`` passes a solid cell before the last ``margin`` metres
    of it (stepped at half the pitch, within the grid's box: the grown solid is at least three cells thick
    across its surface, so no step skips it)."""
    m = starts.shape[0]
    nx, ny, nz = solid.shape
    hi0, hi1, hi2 = origin[0] + nx * pitch, origin[1] + ny * pitch, origin[2] + nz * pitch
    out = np.zeros(m, dtype=np.bool_)
    for i in range(m):
        length = 0.0
        for k in range(3):
            length += (ends[i, k] - starts[i, k]) ** 2
        length = np.sqrt(length)
        if length <= margin:
            continue
        t_in, t_out = 0.0, 1.0 - margin / length
        miss = False
        for k in range(3):
            o = starts[i, k]
            d = ends[i, k] - o
            lo = origin[k]
            hi = hi0 if k == 0 else (hi1 if k == 1 else hi2)
            if abs(d) < 1e-15:
                if o < lo or o > hi:
                    miss = True
                    break
            else:
                ta, tb = (lo - o) / d, (hi - o) / d
                if ta > tb:
                    ta, tb = tb, ta
                t_in, t_out = max(t_in, ta), min(t_out, tb)
                if t_in > t_out:
                    miss = True
                    break
        if miss:
            continue
        dt = 0.5 * pitch / length
        t = t_in
        while t <= t_out:
            ix = int((starts[i, 0] + t * (ends[i, 0] - starts[i, 0]) - origin[0]) / pitch)
            iy = int((starts[i, 1] + t * (ends[i, 1] - starts[i, 1]) - origin[1]) / pitch)
            iz = int((starts[i, 2] + t * (ends[i, 2] - starts[i, 2]) - origin[2]) / pitch)
            if 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz and solid[ix, iy, iz]:
                out[i] = True
                break
            t += dt
    return out


@njit(cache=True)
def segments_blocked(
    starts: Array, ends: Array, triangles: Array, lo: Array, hi: Array, margin: float
) -> NDArray[np.bool_]:
    """Whether a triangle cuts each segment ``starts[i] -> ends[i]`` before its last ``margin`` metres
    (Moller-Trumbore); ``lo``/``hi`` the triangles' bounding box, which most segments miss."""
    m = starts.shape[0]
    out = np.zeros(m, dtype=np.bool_)
    for i in range(m):
        o0, o1, o2 = starts[i, 0], starts[i, 1], starts[i, 2]
        d0, d1, d2 = ends[i, 0] - o0, ends[i, 1] - o1, ends[i, 2] - o2
        length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length <= margin:
            continue
        t_end = 1.0 - margin / length
        # slab test against the box
        t_in, t_out = 0.0, t_end
        miss = False
        for k in range(3):
            o = starts[i, k]
            d = ends[i, k] - o
            if abs(d) < 1e-15:
                if o < lo[k] or o > hi[k]:
                    miss = True
                    break
            else:
                ta, tb = (lo[k] - o) / d, (hi[k] - o) / d
                if ta > tb:
                    ta, tb = tb, ta
                t_in, t_out = max(t_in, ta), min(t_out, tb)
                if t_in > t_out + 1e-12:
                    miss = True
                    break
        if miss:
            continue
        for t in range(triangles.shape[0]):
            a0, a1, a2 = triangles[t, 0, 0], triangles[t, 0, 1], triangles[t, 0, 2]
            e10, e11, e12 = triangles[t, 1, 0] - a0, triangles[t, 1, 1] - a1, triangles[t, 1, 2] - a2
            e20, e21, e22 = triangles[t, 2, 0] - a0, triangles[t, 2, 1] - a1, triangles[t, 2, 2] - a2
            p0, p1, p2 = d1 * e22 - d2 * e21, d2 * e20 - d0 * e22, d0 * e21 - d1 * e20
            det = e10 * p0 + e11 * p1 + e12 * p2
            if abs(det) < 1e-18:
                continue
            inv = 1.0 / det
            s0, s1, s2 = o0 - a0, o1 - a1, o2 - a2
            u = (s0 * p0 + s1 * p1 + s2 * p2) * inv
            if u < 0.0 or u > 1.0:
                continue
            q0, q1, q2 = s1 * e12 - s2 * e11, s2 * e10 - s0 * e12, s0 * e11 - s1 * e10
            v = (d0 * q0 + d1 * q1 + d2 * q2) * inv
            if v < 0.0 or u + v > 1.0:
                continue
            tt = (e20 * q0 + e21 * q1 + e22 * q2) * inv
            if 0.0 <= tt <= t_end:
                out[i] = True
                break
    return out


def warm_up() -> None:
    """Compile both segment tests once (numba caches the machine code beside this file)."""
    tri = np.array([[[0.0, -1.0, 0.5], [1.0, 1.0, 0.5], [-1.0, 1.0, 0.5]]])
    starts, ends = np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0]])
    segments_blocked(starts, ends, tri, tri[0].min(0), tri[0].max(0), END_MARGIN)
    vox = voxelise(tri, 0.1)
    segments_through_voxels(starts, ends, vox.solid, vox.origin, vox.pitch, END_MARGIN)
