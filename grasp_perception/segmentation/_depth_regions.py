"""Region steps of the depth segmenter: growing, boundary statistics, merging, scores."""
from __future__ import annotations

import cv2
import numpy as np

from ._depth_geometry import Planes
from ..config import DepthSegmenterConfig


def grow_labels(seeds: np.ndarray, domain: np.ndarray, *, max_distance: float) -> np.ndarray:
    """
    Give every ``domain`` pixel within ``max_distance`` px the label of its nearest seed.

    Parameters
    ----------
    seeds : (H, W) int32
        Seed labels, 0 = unlabelled.
    domain : (H, W) bool
        Pixels that may receive a label.
    max_distance : float
        Farthest a label reaches from its seed (pixels).

    """
    if seeds.max() == 0:
        return seeds
    src = (seeds == 0).astype(np.uint8)
    dist, nearest = cv2.distanceTransformWithLabels(
        src, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    # DIST_LABEL_PIXEL numbers the zero pixels from 1 in raster order.
    flat = seeds.ravel()
    lut = np.concatenate([[0], flat[flat > 0]]).astype(np.int32)
    out = lut[nearest]
    out[~domain | (dist > max_distance)] = 0
    return out


def region_planes(labels: np.ndarray, points: Planes, usable: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """
    Least-squares plane of each region from its ``usable`` pixels.

    Parameters
    ----------
    labels : (H, W) int32
        Region labels, 0 = none.
    points : (H, W) float32 planes
        Points, camera optical frame (m).
    usable : (H, W) bool
        Pixels with trustworthy points (off edges, measured).

    Returns
    -------
    planes : (max_label + 1, 4) float64 ``[a, b, c, d]``, unit normal towards the camera;
        zero rows for regions with fewer than 10 usable pixels
    rms : (max_label + 1,) float64 rms distance (m) of the pixels to their plane, inf
        where there is no plane

    """
    m = int(labels.max()) + 1
    sel = usable & (labels > 0)
    lab = labels[sel]
    xyz = np.stack([p[sel] for p in points], axis=1).astype(np.float64)
    n = np.bincount(lab, minlength=m).astype(np.float64)
    mean = np.stack([np.bincount(lab, weights=xyz[:, i], minlength=m) for i in range(3)],
                    axis=1) / np.maximum(n, 1)[:, None]
    d = xyz - mean[lab]
    cov = np.zeros((m, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.bincount(lab, weights=d[:, i] * d[:, j],
                                                      minlength=m)
    cov /= np.maximum(n, 1)[:, None, None]
    w, v = np.linalg.eigh(cov)
    normal = v[:, :, 0]
    # Towards the camera: n . centroid < 0.
    normal[np.einsum('ij,ij->i', normal, mean) > 0] *= -1
    planes = np.concatenate([normal, -np.einsum('ij,ij->i', normal, mean)[:, None]], axis=1)
    rms = np.sqrt(np.maximum(w[:, 0], 0.0))
    bad = n < 10
    planes[bad] = 0.0
    rms[bad] = np.inf
    return planes, rms


def _pairs(offset: int):
    """Index pairs ``(axis, a, b)`` of pixels ``offset`` apart along rows and columns."""
    s = offset
    yield 1, (slice(None), slice(None, -s)), (slice(None), slice(s, None))
    yield 0, (slice(None, -s), slice(None)), (slice(s, None), slice(None))


def pair_statistics(labels: np.ndarray, steps: np.ndarray, points: Planes,
                    normals: Planes, rgb: np.ndarray, *, offset: int,
                    planes: np.ndarray | None = None, plane_tol: float = 0.006) -> dict:
    """
    Statistics of the boundaries between neighbouring regions.

    Pixel pairs ``offset`` px apart with different non-zero labels are sampled along rows
    and columns. Returns a dict of (P,) arrays over region pairs: ``a``, ``b`` (labels,
    a < b), ``count`` (pixel pairs), ``step`` (share of pairs across a depth-step edge),
    ``concave`` (share of concave pairs), ``dot`` (mean normal dot product) and
    ``chroma`` (mean rgb-chromaticity distance) and, with ``planes`` ((max_label + 1, 4)
    region planes), ``coplanar`` (share of pairs whose points lie within ``plane_tol``
    per metre of range of the other region's plane); ``perimeter`` (max_label + 1,)
    counts each region's boundary pairs (with any other label, background included).
    """
    # A pair straddles a step edge when the cumulative step count changes between them.
    cum = {1: np.cumsum(steps, axis=1, dtype=np.int32),
           0: np.cumsum(steps, axis=0, dtype=np.int32)}
    rgbf = rgb.astype(np.float32) + 1.0
    # Chromaticity is blind to the shading that differs between faces of one object.
    chrom = rgbf / rgbf.sum(axis=2, keepdims=True)
    codes, feats = [], []
    m = int(labels.max()) + 1
    perimeter = np.zeros(m)
    for axis, ia, ib in _pairs(max(int(offset), 1)):
        la = labels[ia]
        lb = labels[ib]
        diff = la != lb
        perimeter += np.bincount(la[diff], minlength=m) + np.bincount(lb[diff], minlength=m)
        sel = diff & (la > 0) & (lb > 0)
        if not sel.any():
            continue
        pa = [p[ia][sel] for p in points]
        pb = [p[ib][sel] for p in points]
        na = [n[ia][sel] for n in normals]
        nb = [n[ib][sel] for n in normals]
        d = [y - x for x, y in zip(pa, pb)]
        dn = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2) + 1e-9
        step = (cum[axis][ib][sel] - cum[axis][ia][sel]) > 0
        # (n_a - n_b) . (p_a - p_b) < 0 is a concave crease (a valley between two parts).
        conv = -sum((x - y) * e for x, y, e in zip(na, nb, d)) / dn
        ndot = na[0] * nb[0] + na[1] * nb[1] + na[2] * nb[2]
        chroma = np.linalg.norm(chrom[ia][sel] - chrom[ib][sel], axis=1)
        a = np.minimum(la[sel], lb[sel])
        b = np.maximum(la[sel], lb[sel])
        codes.append(a.astype(np.int64) * m + b)
        if planes is not None:
            qa = planes[lb[sel]]
            qb = planes[la[sel]]
            ra = np.abs(pa[0] * qa[:, 0] + pa[1] * qa[:, 1] + pa[2] * qa[:, 2] + qa[:, 3])
            rb = np.abs(pb[0] * qb[:, 0] + pb[1] * qb[:, 1] + pb[2] * qb[:, 2] + qb[:, 3])
            copl = np.maximum(ra, rb) < plane_tol * pa[2]
        else:
            copl = np.zeros(len(a), bool)
        feats.append(np.stack([step, conv < -0.2, ndot, chroma, copl], axis=1))
    if not codes:
        z = np.zeros(0)
        return {'a': z.astype(int), 'b': z.astype(int), 'count': z, 'step': z,
                'concave': z, 'dot': z, 'chroma': z, 'coplanar': z, 'perimeter': perimeter}
    uniq, inv = np.unique(np.concatenate(codes), return_inverse=True)
    f = np.concatenate(feats)
    count = np.bincount(inv).astype(np.float64)

    def mean(x: np.ndarray) -> np.ndarray:
        return np.bincount(inv, weights=x) / count

    return {'a': (uniq // m).astype(int), 'b': (uniq % m).astype(int), 'count': count,
            'step': mean(f[:, 0]), 'concave': mean(f[:, 1]), 'dot': mean(f[:, 2]),
            'chroma': mean(f[:, 3]), 'coplanar': mean(f[:, 4]), 'perimeter': perimeter}


def merge_regions(labels: np.ndarray, stats: dict, cfg: DepthSegmenterConfig, *,
                  planes: np.ndarray | None = None, flat: np.ndarray | None = None,
                  chroma: np.ndarray | None = None) -> np.ndarray:
    """
    Merge neighbouring regions whose boundary shows no object separation.

    Two regions are merged when the boundary between them is long enough, most of it has
    no depth step, it is not concave, and it is either no real crease (a split by noise)
    or a sharp convex one (two faces of one object); the colour across it must be similar
    unless the boundary is most of one region's outline (a label or a stripe of tape).
    With region ``planes`` and ``flat`` ((max_label + 1,) bool, planar regions), two flat
    regions on one plane also count as no crease, whatever the normals at the boundary
    (smeared next to colour edges and invalid bands) say. With ``chroma``
    ((max_label + 1, 3) mean rgb chromaticity per region), a stripe of another colour
    (packing tape) is merged with the two same-coloured regions it separates.
    """
    n = int(labels.max())
    if n == 0 or len(stats['a']) == 0:
        return labels
    smooth = stats['dot'] > np.cos(np.deg2rad(cfg.normal_edge_deg))
    faces = stats['dot'] < np.cos(np.deg2rad(cfg.merge_convex_deg))
    if planes is not None and flat is not None:
        a, b = stats['a'], stats['b']
        same = np.einsum('ij,ij->i', planes[a, :3], planes[b, :3]) > np.cos(np.deg2rad(10.0))
        # Only faces that look up at the camera (labels and tape on tops); bin walls and
        # steep faces are left to the crease tests.
        up = np.abs(planes[:, 2]) > np.cos(np.deg2rad(45.0))
        smooth = smooth | (flat[a] & flat[b] & up[a] & up[b] & same
                           & (stats['coplanar'] > 0.8))
    per = stats['perimeter']
    enclosed = stats['count'] > cfg.merge_enclosed * np.minimum(
        per[stats['a']], per[stats['b']])
    geometric = ((stats['count'] >= cfg.merge_min_boundary_px) & (stats['step'] < 0.5)
                 & (stats['concave'] < cfg.merge_max_concave) & (smooth | faces))
    ok = geometric & ((stats['chroma'] < cfg.merge_max_chroma) | enclosed)
    if chroma is not None:
        ok |= _sandwiched(stats, geometric & ~ok, chroma, cfg.merge_max_chroma)
    parent = np.arange(n + 1)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in np.flatnonzero(ok)[np.argsort(-stats['count'][ok])]:
        ra, rb = find(stats['a'][i]), find(stats['b'][i])
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(n + 1)])
    _, compact = np.unique(roots, return_inverse=True)
    return compact.astype(np.int32)[labels]


def _sandwiched(stats: dict, candidate: np.ndarray, chroma: np.ndarray,
                max_chroma: float) -> np.ndarray:
    """
    (P,) bool: candidate pairs through which a stripe joins two regions of one colour.

    A region whose candidate neighbours (geometrically one surface, colour differing)
    include two of one colour that share most of its outline is a stripe across one
    object (tape), not an object between two others.
    """
    out = np.zeros(len(candidate), bool)
    per = stats['perimeter']
    idx = np.flatnonzero(candidate)
    by_region: dict[int, list[int]] = {}
    for i in idx:
        by_region.setdefault(int(stats['a'][i]), []).append(i)
        by_region.setdefault(int(stats['b'][i]), []).append(i)
    for t, pairs in by_region.items():
        if len(pairs) < 2:
            continue
        other = [int(stats['b'][i] if stats['a'][i] == t else stats['a'][i]) for i in pairs]
        for j in range(len(pairs)):
            for k in range(j + 1, len(pairs)):
                u, v = other[j], other[k]
                shared = stats['count'][pairs[j]] + stats['count'][pairs[k]]
                if (np.linalg.norm(chroma[u] - chroma[v]) < max_chroma
                        and shared > 0.5 * per[t]):
                    out[pairs[j]] = out[pairs[k]] = True
    return out


def boundary_scores(labels: np.ndarray, z: np.ndarray, tol: float) -> np.ndarray:
    """
    (max_label + 1,) float64 share of each region's boundary that stands clear.

    A boundary pixel pair stands clear when the neighbour is background or farther from
    the camera by more than ``tol`` (relative to range).
    """
    m = int(labels.max()) + 1
    good = np.zeros(m)
    total = np.zeros(m)
    for _, ia, ib in _pairs(2):
        for p, q in ((ia, ib), (ib, ia)):
            lp = labels[p]
            lq = labels[q]
            sel = (lp > 0) & (lp != lq)
            zp = z[p][sel]
            clear = (lq[sel] == 0) | (z[q][sel] - zp > tol * zp)
            total += np.bincount(lp[sel], minlength=m)
            good += np.bincount(lp[sel], weights=clear, minlength=m)
    return good / np.maximum(total, 1)
