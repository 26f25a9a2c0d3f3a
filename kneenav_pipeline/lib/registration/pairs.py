"""Oriented point pairs: rigid invariants, the hashed model-side table, closed-form poses.

For an oriented pair (p1, n1), (p2, n2): d = p2 - p1, L = |d|, u = d / L; t1 = angle(n1, u),
t2 = angle(n2, u); a = n1 - (n1.u) u, b = n2 - (n2.u) u; phi = atan2(u.(a x b), a.b) in (-pi, pi],
the signed dihedral angle (Raposo & Barreto 2017's 2 point+normal sets; see registration.md), so
that b/|b| = cos(phi) a/|a| + sin(phi) u x a/|a|. A pair's local frame is e1 = u, e2 = the
direction at phi/2 from a/|a| about u (the bisector of a and b, written so that it never
degenerates: a/|a| + b/|b| vanishes as phi nears +-pi), e3 = e1 x e2; a scene pair matching a
model pair gives R = F_scene F_model^T, t = mean(q) - R mean(p). phi is periodic: its bins wrap
at +-pi, and a model pair matched across the seam has its phi taken on the scene pair's side
(phi +- 2 pi, which turns its bisector by pi), so both frames name the same direction.
Lengths in mm, angles in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_PERP = 0.3          # |a|, |b| below this: a normal nearly along the pair, frame ill-defined


def invariants(p1, n1, p2, n2):
    """(L, t1, t2, phi, ok) for (N,3) arrays; ``ok`` is False for degenerate pairs."""
    d = p2 - p1
    L = np.linalg.norm(d, axis=1)
    u = d / np.maximum(L, 1e-12)[:, None]
    c1, c2 = np.sum(n1 * u, axis=1), np.sum(n2 * u, axis=1)
    a = n1 - c1[:, None] * u
    b = n2 - c2[:, None] * u
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    phi = np.arctan2(np.sum(u * np.cross(a, b), axis=1), np.sum(a * b, axis=1))
    ok = (na > MIN_PERP) & (nb > MIN_PERP) & (L > 1e-9)
    return L, np.arccos(np.clip(c1, -1, 1)), np.arccos(np.clip(c2, -1, 1)), phi, ok


def frames(p1, n1, p2, n2, phi=None) -> np.ndarray:
    """(N,3,3) pair frames with columns e1, e2, e3 (see module docstring). ``phi``: (N,) the
    dihedral angles to build them with (default: the pairs' own, in (-pi, pi]; a value 2 pi away
    gives the frame turned by pi about e1, for a match across the seam)."""
    d = p2 - p1
    u = d / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
    a = n1 - np.sum(n1 * u, axis=1)[:, None] * u
    a /= np.maximum(np.linalg.norm(a, axis=1), 1e-12)[:, None]
    if phi is None:
        b = n2 - np.sum(n2 * u, axis=1)[:, None] * u
        phi = np.arctan2(np.sum(u * np.cross(a, b), axis=1), np.sum(a * b, axis=1))
    half = 0.5 * np.asarray(phi, float)[:, None]
    e2 = np.cos(half) * a + np.sin(half) * np.cross(u, a)
    e3 = np.cross(u, e2)
    return np.stack([u, e2, e3], axis=2)


@dataclass(frozen=True)
class Quantizer:
    """Bins of L (mm) and of the angles (rad); ``angle_rad`` divides 2 pi (phi's bins wrap)."""

    length_mm: float = 3.0
    angle_rad: float = np.radians(10.0)

    def __post_init__(self):
        n = 2 * np.pi / self.angle_rad
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"angle bin {np.degrees(self.angle_rad):g} deg does not divide 360 deg")

    @property
    def phi_bins(self) -> int:
        return int(round(2 * np.pi / self.angle_rad))

    def wrap_phi(self, bp):
        """phi bin indices taken modulo the number of bins (phi = -pi and pi share a bin)."""
        return np.mod(bp, self.phi_bins)

    def bins(self, L, t1, t2, phi):
        return (np.floor(L / self.length_mm).astype(np.int64), np.floor(t1 / self.angle_rad).astype(np.int64),
                np.floor(t2 / self.angle_rad).astype(np.int64),
                self.wrap_phi(np.floor((phi + np.pi) / self.angle_rad).astype(np.int64)))

    @staticmethod
    def key(bL, b1, b2, bp):
        # 12 bits each is ample: L bins < 4096 at 3 mm, angle bins < 40
        return (((bL << 12) | (b1 & 0xFFF)) << 12 | (b2 & 0xFFF)) << 12 | (bp & 0xFFF)


@dataclass
class PairTable:
    """Model pairs sorted by hash key: ``keys`` (M,), ``i``/``j`` (M,) point indices."""
    points: np.ndarray
    normals: np.ndarray
    keys: np.ndarray
    i: np.ndarray
    j: np.ndarray
    quantizer: Quantizer
    band_mm: tuple[float, float]


def build_pair_table(points: np.ndarray, normals: np.ndarray, band_mm: tuple[float, float],
                     quantizer: Quantizer = Quantizer(), chunk: int = 512) -> PairTable:
    """All ordered model pairs with L in ``band_mm``, hashed by their quantized invariants."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    keys, ii, jj = [], [], []
    n = len(points)
    for start in range(0, n, chunk):
        idx = np.arange(start, min(n, start + chunk))
        neigh = tree.query_ball_point(points[idx], band_mm[1])
        i = np.repeat(idx, [len(x) for x in neigh])
        j = np.concatenate([np.asarray(x, np.int64) for x in neigh]) if len(i) else np.zeros(0, np.int64)
        L, t1, t2, phi, ok = invariants(points[i], normals[i], points[j], normals[j])
        ok &= L >= band_mm[0]
        keys.append(quantizer.key(*quantizer.bins(L[ok], t1[ok], t2[ok], phi[ok])))
        ii.append(i[ok].astype(np.int32))
        jj.append(j[ok].astype(np.int32))
    keys = np.concatenate(keys)
    order = np.argsort(keys, kind="stable")
    return PairTable(points, normals, keys[order], np.concatenate(ii)[order], np.concatenate(jj)[order],
                     quantizer, band_mm)


def lookup(table: PairTable, L, t1, t2, phi, max_hits: int, rng: np.random.Generator):
    """For each scene base, model pairs in its bin and the neighbouring bins (3^4); at most
    ``max_hits`` per base (drawn uniformly, with replacement, where it has more). Returns (base
    index, model i, model j) arrays."""
    q = table.quantizer
    bL, b1, b2, bp = q.bins(L, t1, t2, phi)
    offs = np.array(np.meshgrid(*[[-1, 0, 1]] * 4, indexing="ij")).reshape(4, -1).T
    keys = q.key(bL[:, None] + offs[None, :, 0], b1[:, None] + offs[None, :, 1], b2[:, None] + offs[None, :, 2],
                 q.wrap_phi(bp[:, None] + offs[None, :, 3]))                 # (bases, 81)
    lo = np.searchsorted(table.keys, keys, "left")
    count = np.searchsorted(table.keys, keys, "right") - lo                  # (bases, 81)
    cum = np.cumsum(count, axis=1)
    total = cum[:, -1]
    # per base, max_hits of its hits drawn uniformly (with replacement: a repeated hypothesis costs
    # a little scoring, and a base with fewer hits than that takes each once): a draw r in
    # [0, total) falls in the bin whose cumulative count first exceeds it, at offset r - (count before)
    few = total <= max_hits
    draws = np.where(few[:, None], np.arange(max_hits)[None, :], np.floor(rng.random((len(L), max_hits))
                                                                          * total[:, None]).astype(np.int64))
    valid = draws < total[:, None]
    bin_ = (draws[:, :, None] >= cum[:, None, :]).sum(axis=2)               # (bases, max_hits)
    bin_ = np.minimum(bin_, count.shape[1] - 1)
    rows = np.arange(len(L))[:, None]
    before = np.where(bin_ > 0, cum[rows, np.maximum(bin_ - 1, 0)], 0)
    hits = lo[rows, bin_] + draws - before
    base = np.broadcast_to(rows, draws.shape)
    return base[valid].astype(np.int64), table.i[hits[valid]], table.j[hits[valid]]


def poses_from_matches(q1, qn1, q2, qn2, p1, pn1, p2, pn2) -> np.ndarray:
    """(N,4,4) T_scene_model from matched scene pairs (q) and model pairs (p). A model pair matched
    across phi's seam (its phi more than pi from the scene pair's) is framed with phi -+ 2 pi."""
    phi_s = invariants(q1, qn1, q2, qn2)[3]
    phi_m = invariants(p1, pn1, p2, pn2)[3]
    phi_m = phi_m + 2 * np.pi * np.round((phi_s - phi_m) / (2 * np.pi))
    Fs, Fm = frames(q1, qn1, q2, qn2, phi_s), frames(p1, pn1, p2, pn2, phi_m)
    R = Fs @ np.transpose(Fm, (0, 2, 1))
    t = 0.5 * (q1 + q2) - np.einsum("nij,nj->ni", R, 0.5 * (p1 + p2))
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T
