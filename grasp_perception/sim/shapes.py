"""
Object shapes of the synthetic bins: meshes, inside tests and surface normals.

Every shape lives in its own local frame (metres): flat parts and cylinders are
extrusions of a 2-D profile along local +Z, centred on ``z = 0``; boxes and spheres
are centred on the origin. Each :class:`Shape` gives a triangle mesh with outward
normals (for ray casting), an analytic inside test (for checks without relying on
the mesh) and analytic surface normals (so ground truth normals of curved parts are
not faceted).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import Delaunay

SHAPES = ('box', 'cylinder', 'sphere', 'plate', 'lbracket', 'ring', 'ushape', 'crank')
EASY_SHAPES = ('box', 'cylinder')
# Boundary point spacing of extruded profiles (m): fine enough for sub-pixel silhouettes.
EDGE_SPACING_M = 0.002


@dataclass
class Shape:
    """
    A rigid part in its local frame.

    Attributes
    ----------
    name : str
        One of :data:`SHAPES`.
    dims : dict
        JSON-able parameters that rebuild the shape with :func:`make_shape`.
    vertices : (V, 3) float64, local frame, metres
    triangles : (T, 3) int64, counter-clockwise seen from outside
    rings : list of (N, 2) float64
        For extrusions: the profile boundary, outer ring counter-clockwise first,
        then the holes clockwise; empty for boxes and spheres.
    height : float
        Extrusion length along local Z (m), 0 for boxes and spheres.

    """

    name: str
    dims: dict
    vertices: np.ndarray
    triangles: np.ndarray
    rings: list = field(default_factory=list)
    height: float = 0.0

    @property
    def n_holes(self) -> int:
        """Count the through holes (interior rings of the profile)."""
        return max(len(self.rings) - 1, 0)

    @property
    def bounding_radius(self) -> float:
        """Largest vertex distance from the local origin (m)."""
        return float(np.linalg.norm(self.vertices, axis=1).max())

    def volume_centroid(self) -> np.ndarray:
        """(3,) centre of mass of the solid (uniform density), local frame."""
        a, b, c = (self.vertices[self.triangles[:, i]] for i in range(3))
        vol = np.einsum('ij,ij->i', a, np.cross(b, c)) / 6.0
        if abs(vol.sum()) < 1e-15:
            return self.vertices.mean(axis=0)
        return ((a + b + c) / 4.0 * vol[:, None]).sum(axis=0) / vol.sum()

    def contains(self, points: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: local points inside the solid by at least ``margin`` metres."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d = self.dims
        if self.name in ('box', 'plate'):
            half = np.array(d['size']) / 2.0 - margin
            return np.all(np.abs(p) <= half, axis=1)
        if self.name == 'sphere':
            return np.linalg.norm(p, axis=1) <= d['radius'] - margin
        if self.name == 'cylinder':
            r = np.hypot(p[:, 0], p[:, 1])
            return (r <= d['radius'] - margin) & (np.abs(p[:, 2]) <= self.height / 2 - margin)
        inside = np.abs(p[:, 2]) <= self.height / 2 - margin
        inside &= points_in_rings(p[:, :2], self.rings)
        if margin > 0 and inside.any():
            idx = np.nonzero(inside)[0]
            inside[idx] = distance_to_rings(p[idx, :2], self.rings) >= margin
        return inside

    def surface_normals(self, points: np.ndarray, facet_normals: np.ndarray) -> np.ndarray:
        """
        (N, 3) unit outward normals at local surface ``points``.

        Curved surfaces (sphere, cylinder side) use the analytic normal; flat faces
        keep the mesh facet normal ``facet_normals`` (N, 3), local frame.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = np.array(facet_normals, dtype=np.float64).reshape(-1, 3)
        if self.name == 'sphere':
            n = p.copy()
        elif self.name == 'cylinder':
            side = np.abs(n[:, 2]) < 0.5
            n[side, 2] = 0.0
            n[side, :2] = p[side, :2]
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.maximum(norm, 1e-12)


# -- 2-D profiles -------------------------------------------------------------------------

def _circle(center, radius: float, *, clockwise: bool = False, n: int | None = None
            ) -> np.ndarray:
    if n is None:
        n = max(24, int(np.ceil(2 * np.pi * radius / EDGE_SPACING_M)))
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    if clockwise:
        a = -a
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=1)


def _densify(polygon: np.ndarray, spacing: float = EDGE_SPACING_M) -> np.ndarray:
    """Insert points so no boundary edge is longer than ``spacing``."""
    out = []
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0)):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        t = np.arange(k)[:, None] / k
        out.append(a + t * (b - a))
    return np.concatenate(out)


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def points_in_rings(points: np.ndarray, rings: list) -> np.ndarray:
    """(N,) bool even-odd inside test of 2-D ``points`` against polygon ``rings``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    inside = np.zeros(len(p), dtype=bool)
    for ring in rings:
        a = ring
        b = np.roll(ring, -1, axis=0)
        ay, by = a[None, :, 1], b[None, :, 1]
        py = p[:, 1:2]
        crosses = (ay > py) != (by > py)
        with np.errstate(divide='ignore', invalid='ignore'):
            x_at = a[None, :, 0] + (py - ay) * (b[None, :, 0] - a[None, :, 0]) / (by - ay)
        inside ^= (np.sum(crosses & (p[:, 0:1] < x_at), axis=1) % 2).astype(bool)
    return inside


def distance_to_rings(points: np.ndarray, rings: list) -> np.ndarray:
    """(N,) distance (m) of 2-D ``points`` to the nearest boundary segment of ``rings``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a = np.concatenate(rings)
    b = np.concatenate([np.roll(r, -1, axis=0) for r in rings])
    ab = b - a
    best = np.full(len(p), np.inf)
    for start in range(0, len(p), 512):
        q = p[start:start + 512, None, :]
        t = np.clip(np.sum((q - a) * ab, axis=2) / np.maximum(np.sum(ab * ab, axis=1), 1e-18),
                    0.0, 1.0)
        d = np.linalg.norm(q - (a + t[..., None] * ab), axis=2)
        best[start:start + 512] = d.min(axis=1)
    return best


def triangulate_rings(rings: list) -> np.ndarray:
    """
    (T, 3) counter-clockwise triangles over the concatenated ring points.

    Delaunay of the boundary points alone keeps every short boundary edge (their
    diametral circles are empty for densely sampled boundaries without sharp spikes);
    triangles whose centroid is outside the profile are dropped, and the area check
    catches any boundary edge Delaunay did not keep.
    """
    points = np.concatenate(rings)
    tri = Delaunay(points).simplices
    centroids = points[tri].mean(axis=1)
    tri = tri[points_in_rings(centroids, rings)]
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    area = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                  - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    tri[area < 0] = tri[area < 0][:, [0, 2, 1]]
    want = sum(_signed_area(r) for r in rings)
    if abs(np.abs(area).sum() - want) > 1e-6 * max(want, 1e-9) + 1e-9:
        raise ValueError(f'profile triangulation covers {np.abs(area).sum():.6g} m^2, '
                         f'profile has {want:.6g} m^2')
    return tri.astype(np.int64)


def extrude(rings: list, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Watertight prism mesh of a profile, centred on ``z = 0``; returns (V, 3), (T, 3)."""
    rings = [np.asarray(r, dtype=np.float64) for r in rings]
    cap = triangulate_rings(rings)
    pts = np.concatenate(rings)
    n = len(pts)
    half = height / 2.0
    vertices = np.concatenate([np.c_[pts, np.full(n, -half)], np.c_[pts, np.full(n, half)]])
    faces = [cap + n, cap[:, ::-1]]
    start = 0
    for ring in rings:
        k = len(ring)
        i = start + np.arange(k)
        j = start + (np.arange(k) + 1) % k
        faces.append(np.stack([i, j, j + n], axis=1))
        faces.append(np.stack([i, j + n, i + n], axis=1))
        start += k
    return vertices, np.concatenate(faces).astype(np.int64)


# -- shape builders -------------------------------------------------------------------------

def _box_mesh(size) -> tuple[np.ndarray, np.ndarray]:
    sx, sy, sz = np.asarray(size, dtype=np.float64) / 2.0
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    # Vertex index = 4*ix + 2*iy + iz.
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tri = []
    for a, b, c, d in quads:
        tri += [(a, b, c), (a, c, d)]
    return v, np.array(tri, dtype=np.int64)


def _sphere_mesh(radius: float) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=24)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, np.int64)


def _crank_rings(d: dict) -> list:
    """Two bosses (radii R1 > R2) joined by their outer tangents, one hole in each."""
    r1, r2, length = d['boss_radius_big'], d['boss_radius_small'], d['hole_distance']
    c1, c2 = np.array([-length / 2, 0.0]), np.array([length / 2, 0.0])
    phi = np.arccos((r1 - r2) / length)
    n2 = max(12, int(2 * phi * r2 / EDGE_SPACING_M))
    n1 = max(12, int(2 * (np.pi - phi) * r1 / EDGE_SPACING_M))
    a2 = np.linspace(-phi, phi, n2)
    a1 = np.linspace(phi, 2 * np.pi - phi, n1)
    arc2 = c2 + r2 * np.stack([np.cos(a2), np.sin(a2)], axis=1)
    arc1 = c1 + r1 * np.stack([np.cos(a1), np.sin(a1)], axis=1)
    outer = _densify(np.concatenate([arc2, arc1]))
    return [outer,
            _circle(c1, d['hole_radius_big'], clockwise=True),
            _circle(c2, d['hole_radius_small'], clockwise=True)]


def _profile_rings(name: str, d: dict) -> list:
    if name == 'cylinder':
        return [_circle((0.0, 0.0), d['radius'], n=96)]
    if name == 'ring':
        return [_circle((0.0, 0.0), d['outer_radius']),
                _circle((0.0, 0.0), d['inner_radius'], clockwise=True)]
    if name == 'lbracket':
        a, b, w = d['leg_a'], d['leg_b'], d['arm_width']
        poly = np.array([[0, 0], [a, 0], [a, w], [w, w], [w, b], [0, b]], dtype=np.float64)
        return [_densify(poly - np.array([a / 2, b / 2]))]
    if name == 'ushape':
        wd, dp, arm, base = d['width'], d['depth'], d['arm_width'], d['base_width']
        poly = np.array([[0, 0], [wd, 0], [wd, dp], [wd - arm, dp], [wd - arm, base],
                         [arm, base], [arm, dp], [0, dp]], dtype=np.float64)
        return [_densify(poly - np.array([wd / 2, dp / 2]))]
    if name == 'crank':
        return _crank_rings(d)
    raise ValueError(f'shape {name!r} is not an extrusion')


def make_shape(name: str, dims: dict) -> Shape:
    """
    Build a :class:`Shape` from its name and ``dims`` (metres).

    dims per shape: box/plate ``size`` [x, y, z]; cylinder ``radius``, ``height``;
    sphere ``radius``; lbracket ``leg_a``, ``leg_b``, ``arm_width``, ``thickness``;
    ring ``outer_radius``, ``inner_radius``, ``thickness``; ushape ``width``, ``depth``,
    ``arm_width``, ``base_width``, ``thickness``; crank ``hole_distance``,
    ``boss_radius_big``, ``boss_radius_small``, ``hole_radius_big``,
    ``hole_radius_small``, ``thickness``.
    """
    if name not in SHAPES:
        raise ValueError(f'unknown shape {name!r}; known: {SHAPES}')
    dims = dict(dims)
    if name in ('box', 'plate'):
        size = np.asarray(dims.get('size', ()), dtype=np.float64)
        if size.shape != (3,) or np.any(size <= 0):
            raise ValueError(f'{name} size must be 3 positive lengths, got {dims.get("size")}')
        v, t = _box_mesh(size)
        return Shape(name=name, dims=dims, vertices=v, triangles=t)
    if name == 'sphere':
        if dims.get('radius', 0) <= 0:
            raise ValueError(f'sphere radius must be > 0, got {dims.get("radius")}')
        v, t = _sphere_mesh(dims['radius'])
        return Shape(name=name, dims=dims, vertices=v, triangles=t)
    height = dims['height'] if name == 'cylinder' else dims['thickness']
    if height <= 0:
        raise ValueError(f'{name} height/thickness must be > 0, got {height}')
    rings = _profile_rings(name, dims)
    v, t = extrude(rings, height)
    return Shape(name=name, dims=dims, vertices=v, triangles=t, rings=rings, height=height)


def random_dims(name: str, rng: np.random.Generator, *, scale: float = 1.0) -> dict[str, Any]:
    """Random plausible dimensions (m) of a shape; ``scale`` shrinks parts for dense piles."""
    u = rng.uniform
    s = scale
    if name == 'box':
        return {'size': sorted((float(u(0.03, 0.15) * s) for _ in range(3)), reverse=True)}
    if name == 'cylinder':
        return {'radius': float(u(0.015, 0.06) * s), 'height': float(u(0.03, 0.15) * s)}
    if name == 'sphere':
        return {'radius': float(u(0.015, 0.04) * s)}
    if name == 'plate':
        a, b = sorted((u(0.05, 0.15) * s, u(0.04, 0.12) * s), reverse=True)
        return {'size': [float(a), float(b), float(u(0.004, 0.012))]}
    if name == 'lbracket':
        w = u(0.015, 0.035) * s
        return {'leg_a': float(u(0.06, 0.14) * s), 'leg_b': float(u(0.05, 0.12) * s),
                'arm_width': float(w), 'thickness': float(u(0.006, 0.02))}
    if name == 'ring':
        outer = u(0.03, 0.06) * s
        return {'outer_radius': float(outer), 'inner_radius': float(outer * u(0.5, 0.72)),
                'thickness': float(u(0.008, 0.03))}
    if name == 'ushape':
        wd = u(0.06, 0.12) * s
        arm = u(0.15, 0.25) * wd
        dp = u(0.05, 0.10) * s
        return {'width': float(wd), 'depth': float(dp), 'arm_width': float(arm),
                'base_width': float(u(0.2, 0.35) * dp), 'thickness': float(u(0.008, 0.025))}
    if name == 'crank':
        big = u(0.016, 0.026) * s
        small = big * u(0.6, 0.75)
        return {'hole_distance': float(u(2.6, 4.0) * big), 'boss_radius_big': float(big),
                'boss_radius_small': float(small), 'hole_radius_big': float(big * u(0.45, 0.6)),
                'hole_radius_small': float(small * u(0.35, 0.5)),
                'thickness': float(u(0.006, 0.015))}
    raise ValueError(f'unknown shape {name!r}; known: {SHAPES}')


def rot_x(a: float) -> np.ndarray:
    """Rotation matrix about +X by ``a`` radians."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation matrix about +Z by ``a`` radians."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rot_axis(axis: np.ndarray, a: float) -> np.ndarray:
    """Rotation matrix about unit ``axis`` by ``a`` radians (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def random_rest_rotation(shape: Shape, rng: np.random.Generator) -> np.ndarray:
    """Draw a stable resting orientation (local -> rest frame, before yaw) of ``shape``."""
    if shape.name == 'sphere':
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x, y, z, w = q
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    flip = rot_x(np.pi) if rng.random() < 0.5 else np.eye(3)
    if shape.name == 'box':
        size = np.asarray(shape.dims['size'])
        # Mostly the largest face down, sometimes on a side or standing on end.
        down = rng.choice(3, p=[0.1, 0.3, 0.6])  # axis index that points up
        axis_up = int(np.argsort(size)[::-1][[0, 1, 2][down]])
        perms = {0: np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),  # local x -> up
                 1: np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]),  # local y -> up
                 2: np.eye(3)}
        return perms[axis_up] @ flip
    if shape.name == 'cylinder':
        r, h = shape.dims['radius'], shape.dims['height']
        upright = 0.7 if h < 2 * r else 0.25
        if rng.random() < upright:
            return flip
        return rot_x(np.pi / 2) @ rot_z(rng.uniform(0, 2 * np.pi))
    if shape.name == 'lbracket' and rng.random() < 0.3:
        # Angle-bracket pose: the profile stands upright, leg_a flat on the support.
        return rot_x(np.pi / 2)
    return flip
