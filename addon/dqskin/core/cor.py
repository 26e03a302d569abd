# SPDX-License-Identifier: GPL-3.0-or-later
"""Centers of Rotation skinning (Le & Hodgins, SIGGRAPH 2016): the bind and the per-frame kernel.

Numpy and the standard library only. Why one module of about 1100 lines: the bind's sums per bone
pair (direct with a pruning window, or Chebyshev interpolation in one of two coordinate systems) and
the recompute pass for flagged vertices share the pair set-up and one error bound; split over files,
the bound could no longer be read in one place. The per-frame step is small and runs on
``core.kernels.cor_chunk``.

Shapes as in :mod:`dqskin.core.skinning`::

    points    (N, 3) float   rest positions
    triangles (T, 3) int     corner indices into points (quads/n-gons: see :func:`triangulate`)
    indices   (N, k) int     bone of each influence slot; weights (N, k) float >= 0, 0 = unused
    centers   (N, 3) float64 the rest-pose centre of rotation of each vertex

The bind (:func:`rotation_centers`)
-----------------------------------
Weights are normalised per vertex (a bone named in two slots gets the sum). Similarity of two
weight vectors, over ordered bone pairs (unordered pairs give half of it; the 2 cancels)::

    s(wp, wv) = sum_{j != k} wp_j wp_k wv_j wv_k exp(-(wp_j wv_k - wp_k wv_j)^2 / sigma^2)

and the centre of vertex i is ``sum_t s(w_i, w_t) A_t c_t / sum_t s(w_i, w_t) A_t`` over the
triangles t (area A_t, centroid c_t, weight w_t = mean of its corners' weights) of the mesh
after subdivision. A zero denominator (e.g. a vertex with one bone) gives the vertex itself.

Subdivision rule (``max_weight_distance`` = d, None = none). Each triangle is treated on its
own (the formula reads only each triangle's area, centroid and mean weight, so the result need
not be a conforming mesh): while the largest Euclidean weight distance |w_a - w_b| of its three
edges, taken in the order (c0, c1), (c1, c2), (c2, c0), exceeds d, the edge with the largest
distance (the first of them on a tie) is split at its midpoint m (position and weights linear:
the averages of its ends) and the triangle (a, b, o), o opposite, is replaced by (a, m, o) and
(m, b, o). This is longest-edge bisection in weight space: it terminates, and every final edge
has weight distance <= d. Deterministic: the same input gives the same triangles.

How it is fast (equal to the brute force of the tests to 1e-10 of the bounding-box diagonal):

- a pair (j, k) contributes only where vertex and triangle both weight j and k: the work is per
  bone pair, on just those vertices and triangles;
- identical vertex weight rows have identical centres (computed once); triangles whose corners
  have the same weight rows are merged before subdivision (their A and A c summed), and inside
  a pair, vertices with equal (w_j, w_k) and triangles with equal (w_tj, w_tk) are merged too;
- per pair, the cheaper of two evaluations of P(a) = sum_t F_t exp(-x^2/sigma^2), F_t =
  w_tj w_tk A_t (c_t, 1) (centroids taken relative to the bounding-box centre, |c_t| <= diag/2):

  * direct, pruned: with (w_j, w_k) = s_a (1 - u, u) and (w_tj, w_tk) = s_b (1 - t, t), the
    exponent's argument is x = s_a s_b (t - u). Triangles are grouped by s_b (levels 0.25, 0.5,
    0.75, 0.9) and sorted by t in each group; for a block of vertices (u in [u0, u1],
    s_a >= sa) and a group (s_b >= sb) only t in [u0 - X / (sa sb), u1 + X / (sa sb)] is
    visited, the only place where |x| <= X can hold, X = sigma sqrt(ln(1/PRUNE_EPS)): every
    skipped term has exp(-x^2/sigma^2) < PRUNE_EPS = 1e-18, error factor e = PRUNE_EPS;
  * two-sided Chebyshev interpolation (when the pair is large): the kernel is interpolated on
    tensor grids of first-kind Chebyshev nodes over the pair's boxes of (w_j, w_k) and of
    (w_tj, w_tk), or, where that is cheaper, of (s, u) = (w_j + w_k, w_k / s) and (s_b, t)
    (x = s_a s_b (t - u): a joint whose weights run from (1, 0) to (0, 1) is a thin box
    there), with 5.1 r + 14 nodes along a side spanning r kernel widths (sigma over the
    largest coefficient of that coordinate in x; one node when r <= CHEB_EPS / 0.86). That rule
    interpolates a unit Gaussian within CHEB_EPS = 1e-14 per side (checked in the tests), so
    with Lebesgue constants L1..L3 the pair sum is within e sum_t F_t,
    e = CHEB_EPS ((1 + L1) + L1 L2 (1 + L3)). Interpolation reads every entry of the pair once
    (no deduplication or sorting is needed for it). Up to 29 nodes a side the interpolant is
    evaluated in the Chebyshev polynomial basis (T_k by their recurrence, then a small matrix to
    the node values: matrix products only, no division per point and node); its rounding stays
    under CHEB_EPS there (checked in the tests with the node rule), beyond it the barycentric form
    is used;
  * the pairs are streamed: the set-up keeps, per pair, only flat indices (8 bytes an entry) into
    the vertex and triangle weight rows; a pair's weights and F are gathered from them when it is
    summed and freed after, and the recompute pass below gathers again, for the flagged rows
    only. Memory is linear in the mesh: the rows, the index, the totals and one pair (its
    temporaries in chunks of 4096 points);
  * the pairs can be shared out over threads (``_THREADS``; 1 by default: the interpolation's
    matrix products already use every core); progress and cancel stay on the calling thread.

  The bound: with S_i = sum over the pairs of w_j w_k e_pair sum_t w_tj w_tk A_t, the
  denominator is off by at most S_i and the numerator by S_i diag / 2, so the centre (a ratio
  whose exact value lies in the bounding box) moves by at most about S_i diag / D_i, D_i the
  computed denominator. Every vertex row with S_i > 1e-10 D_i (this includes D_i = 0 with
  anything skipped) is recomputed directly with every term (pair by pair, after all pairs), so
  all centres are within about 1e-10 of the bounding-box diagonal of the exact formula.

Per frame (:func:`cor`)
-----------------------
q_i = normalize(sum_j w_ij q_j), each bone's quaternion entering with the sign that puts it
in the hemisphere of the running sum, in the vertex's slot order (exactly the rule of
:func:`dqskin.core.skinning.dqs`); the bones' quaternions are those of Blender's
``mat4_to_dquat`` (:func:`dqskin.core.dquat.bone_dual_quats`: for a scaled bone, the rotation of
its rigid part). Then::

    v' = R(q_i) S_i (v - p*_i) + LBS(p*_i)      n' = unit(R(q_i) cof(S_i) n)

LBS(p*) is :func:`dqskin.core.skinning.lbs` of the centre (it carries translation, scale and
shear of the bones); S_i = sum_j w_ij S_j / sum_j w_ij blends the bones' 3x3 scale matrices of
``bone_dual_quats`` (identity for bones without scale), so a uniformly scaled rig scales the
offset from the centre too, and a bone scaled to zero collapses the vertices it owns alone, as
LBS does, with no NaN (where the normal vanishes the rest normal is kept). A vertex with one
bone has p* = v, so v' is exactly its LBS position. Vertices with total weight <= 1e-4 stay.

It runs on the chunks and threads of :mod:`dqskin.core.skinning` (its ``_prepare``/``_execute``)
with one kernel, :func:`dqskin.core.kernels.cor_chunk`: a single pass over the influence slots
sums each vertex's LBS matrix, quaternion and scale matrix (one matrix product where the chunk
has dense weights; DQS's sign test on the quaternion rows only where the chunk can flip), then
LBS(p*) and the rotation of p - p* are applied in float32, structure of arrays, as DQS is.
Chunks whose vertices have one bone each run the LBS kernel itself. Pass the centres as
float32 (as Blender stores them) to save a conversion per frame.
"""

import functools
import math
import threading

import numpy as np

from . import checks, kernels, skinning
from .dquat import bone_dual_quats

__all__ = ["PRUNE_EPS", "CHEB_EPS", "rotation_centers", "triangulate", "cor", "prepare_centers"]

#: Terms whose Gaussian factor is below this are skipped by the bind's pruning (see above).
PRUNE_EPS = 1e-18
# A vertex keeps its pruned centre only if PRUNE_EPS * S_i <= _PRUNE_TOL * D_i.
_PRUNE_TOL = 1e-10
# Threads of the bind's pair sums. 1: the large matrix products of the interpolation already run
# on every core (OpenBLAS), and threads over pairs on top were measured slower here (2 cores, busy).
_THREADS = 1
# Elements of one vertex-by-triangle block of the pair kernel.
_BLOCK = 1 << 19
# Refuse subdivisions expected to make more triangles than this (memory).
_MAX_SUBDIVIDED = 5e7
# Triangles handled at once while building their local weights and subdividing.
_TRI_CHUNK = 1 << 15

_RNG_WORDS = np.random.default_rng(20161).integers(1, 2**63 - 1, size=64, dtype=np.int64).astype(np.uint64) | 1


# ------------------------------------------------------------------------------------------------
# Input checks
# ------------------------------------------------------------------------------------------------


def _float_array(a, name, shape_text, ndim, cols=None):
    try:
        a = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array of numbers {shape_text}: {exc}") from None
    if a.ndim != ndim or (cols is not None and a.shape[1] != cols):
        raise ValueError(f"{name} must have shape {shape_text}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or Inf")
    return a


def _int_array(a, name, shape_text, cols=None):
    a = np.asarray(a)
    if a.size == 0 and a.ndim == 2 and (cols is None or a.shape[1] == cols):
        return a.astype(np.int64)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be integers {shape_text}, got dtype {a.dtype}")
    if a.ndim != 2 or (cols is not None and a.shape[1] != cols):
        raise ValueError(f"{name} must have shape {shape_text}, got {a.shape}")
    return a.astype(np.int64)


def _check_bind(points, triangles, indices, weights, sigma, max_weight_distance, progress):
    points = _float_array(points, "points", "(N, 3)", 2, 3)
    n = len(points)
    triangles = _int_array(triangles, "triangles", "(T, 3)", 3)
    if len(triangles) and (triangles.min() < 0 or triangles.max() >= n):
        raise ValueError(f"triangles: corner indices must lie in [0, {n}) for {n} points")
    indices = _int_array(indices, "indices", "(N, k)")
    weights = _float_array(weights, "weights", "(N, k)", 2)
    if indices.shape != weights.shape or len(indices) != n:
        raise ValueError(f"indices and weights must both have shape ({n}, k); got {indices.shape} and {weights.shape}")
    if (weights < 0).any():
        raise ValueError("weights must not be negative")
    used = weights > 0
    if (used & (indices < 0)).any():
        raise ValueError("indices: a weighted slot names a negative bone index")
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float, np.integer, np.floating)):
        raise ValueError(f"sigma must be a positive number, got {sigma!r}")
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")
    if max_weight_distance is not None:
        ok = isinstance(max_weight_distance, (int, float, np.integer, np.floating)) and not isinstance(
            max_weight_distance, bool
        )
        if not ok or not (math.isfinite(max_weight_distance) and max_weight_distance > 0):
            raise ValueError(f"max_weight_distance must be a positive number or None, got {max_weight_distance!r}")
    if progress is not None and not callable(progress):
        raise ValueError("progress must be callable (fraction) or None")
    return points, triangles, indices, weights


# ------------------------------------------------------------------------------------------------
# Rows of weights: sparse, sorted by bone, padded with the sentinel bone B
# ------------------------------------------------------------------------------------------------


def _unique_rows(a):
    """(first, inverse) of the distinct rows of a 2-D int64/float64 array (exact comparison)."""
    if len(a) == 0:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    a = np.ascontiguousarray(a)
    words = a.view(np.uint64).reshape(len(a), -1)
    mult = _RNG_WORDS[np.arange(words.shape[1]) % len(_RNG_WORDS)]
    h = np.zeros(len(a), np.uint64)
    for c in range(words.shape[1]):  # a multiplicative hash, wrapping mod 2^64
        h ^= words[:, c] * mult[c]
        h = (h << np.uint64(7)) | (h >> np.uint64(57))
    _, first, inverse = np.unique(h, return_index=True, return_inverse=True)
    if not (a[first[inverse]] == a).all():  # a hash collision: compare exactly instead
        _, first, inverse = np.unique(a, axis=0, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


def _sparse_rows(indices, weights, sentinel):
    """Per-vertex rows: bones (N, k) sorted ascending (sentinel after the used ones), weights
    normalised to sum 1, a bone in two slots merged into one."""
    n, k = indices.shape
    bones = np.where(weights > 0, indices, sentinel)
    w = np.where(weights > 0, weights, 0.0)
    order = np.argsort(bones, axis=1, kind="stable")
    bones = np.take_along_axis(bones, order, axis=1)
    w = np.take_along_axis(w, order, axis=1)
    for j in range(1, k):  # merge runs of equal bones into their last slot
        dup = (bones[:, j] == bones[:, j - 1]) & (bones[:, j] < sentinel)
        if dup.any():
            w[dup, j] += w[dup, j - 1]
            w[dup, j - 1] = 0.0
            bones[dup, j - 1] = sentinel
    if k > 1:
        order = np.argsort(bones, axis=1, kind="stable")
        bones = np.take_along_axis(bones, order, axis=1)
        w = np.take_along_axis(w, order, axis=1)
    total = w.sum(axis=1, keepdims=True)
    w = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
    return bones, w


def _local_weights(rows, ubones, uweights, sentinel):
    """For triangles given as (T, 3) row ids: their bones (T, m) (the union of the corners'
    bones, sorted, sentinel-padded) and the corner weights over them (T, 3, m)."""
    t = len(rows)
    small = np.int16 if sentinel < 2**15 - 1 else np.int64  # sorts and compares of small ints are faster
    kb = ubones[rows].astype(small)  # (T, 3, k)
    kw = uweights[rows]
    flat = np.sort(kb.reshape(t, -1), axis=1)
    if flat.shape[1] > 1:
        dup = flat[:, 1:] == flat[:, :-1]
        flat[:, 1:][dup] = sentinel
        flat = np.sort(flat, axis=1)
    m = max(1, int((flat < sentinel).sum(axis=1).max())) if t else 1
    bs = np.ascontiguousarray(flat[:, :m])
    # each corner bone's place in its triangle's (sorted) union: the number of union bones below
    # it, in m compare-and-add passes over small integers (3x faster than a search of the sorted
    # keys); an unused slot (the sentinel) counts all m and lands in a spare column m, so the
    # scatter needs no mask
    kbf = kb.reshape(t, -1)
    pos = (kbf >= sentinel).astype(np.int8 if m < 127 else np.int64)
    for j in range(1, m):
        pos += bs[:, j : j + 1] <= kbf  # bones[:, 0] <= every used corner bone
    base = np.arange(t * 3, dtype=np.int64).reshape(t, 3, 1) * (m + 1)
    cw = np.zeros((t, 3, m + 1))
    cw.reshape(-1)[(base + pos.reshape(kb.shape)).reshape(-1)] = kw.reshape(-1)
    return bs.astype(np.int64), cw[:, :, :m]


_EDGES = ((0, 1), (1, 2), (2, 0))


def _subdivide(pos, cw, limit):
    """Longest-weight-edge bisection (module docstring) of triangles pos (T, 3, 3) with corner
    weights cw (T, 3, m). Returns (owner (T',) index into the input, pos', cw')."""
    owner = np.arange(len(pos))
    done_owner, done_pos, done_cw = [], [], []
    for _ in range(200):
        if not len(pos):
            break
        d = np.stack([np.linalg.norm(cw[:, a] - cw[:, b], axis=1) for a, b in _EDGES], axis=1)
        split = d.max(axis=1) > limit
        keep = ~split
        done_owner.append(owner[keep])
        done_pos.append(pos[keep])
        done_cw.append(cw[keep])
        if not split.any():
            pos = pos[:0]
            break
        pos, cw, owner, d = pos[split], cw[split], owner[split], d[split]
        e = np.argmax(d, axis=1)  # the first of equal maxima
        ia = e
        ib = (e + 1) % 3
        io = (e + 2) % 3
        r = np.arange(len(pos))
        pa, pb, po = pos[r, ia], pos[r, ib], pos[r, io]
        wa, wb, wo = cw[r, ia], cw[r, ib], cw[r, io]
        pm, wm = 0.5 * (pa + pb), 0.5 * (wa + wb)
        pos = np.concatenate([np.stack([pa, pm, po], axis=1), np.stack([pm, pb, po], axis=1)])
        cw = np.concatenate([np.stack([wa, wm, wo], axis=1), np.stack([wm, wb, wo], axis=1)])
        owner = np.concatenate([owner, owner])
    else:
        raise RuntimeError("subdivision did not converge")  # cannot happen: bisection halves
    return np.concatenate(done_owner), np.concatenate(done_pos), np.concatenate(done_cw)


def _area_centroid(pos):
    """Areas (T,) and centroids (T, 3) of triangles pos (T, 3, 3)."""
    cross = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1), pos.sum(axis=1) / 3.0


# ------------------------------------------------------------------------------------------------
# The pair kernel
# ------------------------------------------------------------------------------------------------


# Rows of weights handled at once while indexing the pairs (bounds the temporaries).
_INDEX_ROWS = 1 << 15


def _pair_ids(bones, count, sentinel, bone_count, table, flat_base):
    """(ids, flat_j, flat_k) of the pair entries of the rows ``bones`` (r, m) (``count`` used
    slots each), in (slot q, slot p, row) order; flat indices are offset by ``flat_base``."""
    dense, codes_table, pair_count = table
    m = bones.shape[1]
    flat_type = np.int32 if flat_base + bones.size < 2**31 else np.int64
    id_type = np.uint16 if pair_count < 65535 else np.int32
    ids, fj, fk = [], [], []
    for q in range(1, m):
        has = np.flatnonzero(count > q)
        if not len(has):
            break
        bq = bones[has, q]
        base = (has * m + flat_base).astype(flat_type)
        for p in range(q):
            code = bones[has, p] * bone_count + bq
            if dense:
                pid = codes_table[code]
            else:  # sorted distinct codes: their positions (pair_count: not among them)
                pos = np.minimum(np.searchsorted(codes_table, code), len(codes_table) - 1)
                pid = np.where(codes_table[pos] == code, pos, pair_count)
            ids.append(pid.astype(id_type))
            fj.append(base + p)
            fk.append(base + q)
    if not ids:
        return np.empty(0, id_type), np.empty(0, flat_type), np.empty(0, flat_type)
    return np.concatenate(ids), np.concatenate(fj), np.concatenate(fk)


def _pair_index(bones, sentinel, bone_count, table):
    """The entries (row, slot p, slot q) with p < q both used, of padded sorted rows ``bones``
    (R, m), grouped by bone pair: ``table`` (:func:`_make_table`, from the vertex side) maps a pair
    code j * B + k to its pair id. Returns (starts (P + 1,), flat_j, flat_k): the entries of pair g
    are ``[starts[g], starts[g + 1])``, each as flat indices row * m + slot into the (R, m)
    arrays (int32 where they fit), a row at most once per pair. Entries of pairs without an id
    are dropped.

    Two passes over blocks of rows (``_INDEX_ROWS``): the first counts the entries of each pair,
    the second sorts each block's entries by pair (16-bit ids where there are fewer than 65535
    pairs: a radix sort, linear) and copies them to their pair's place. Memory: the result
    (8 bytes an entry) and one block's temporaries."""
    pair_count = table[2]
    flat_type = np.int32 if bones.size < 2**31 else np.int64
    if pair_count == 0:
        return np.zeros(1, np.int64), np.empty(0, flat_type), np.empty(0, flat_type)
    count = (bones < sentinel).sum(axis=1)
    m = bones.shape[1]
    blocks = range(0, len(bones), _INDEX_ROWS)

    def block(s):
        return _pair_ids(bones[s : s + _INDEX_ROWS], count[s : s + _INDEX_ROWS], sentinel, bone_count, table, s * m)

    sizes = np.zeros((len(blocks), pair_count + 1), np.int64)
    for i, s in enumerate(blocks):
        sizes[i] = np.bincount(block(s)[0], minlength=pair_count + 1)
    starts = np.zeros(pair_count + 1, np.int64)
    np.cumsum(sizes[:, :pair_count].sum(axis=0), out=starts[1:])
    fj = np.empty(int(starts[-1]), flat_type)
    fk = np.empty(int(starts[-1]), flat_type)
    at = starts[:-1].copy()  # where each pair's next block goes
    for i, s in enumerate(blocks):
        ids, bj, bk = block(s)
        order = np.argsort(ids, kind="stable")  # radix sort for 16-bit ids
        cut = np.concatenate([[0], np.cumsum(sizes[i])])
        bj, bk = bj[order], bk[order]
        for g in np.flatnonzero(sizes[i, :pair_count]):
            lo, hi = cut[g], cut[g + 1]
            fj[at[g] : at[g] + hi - lo] = bj[lo:hi]
            fk[at[g] : at[g] + hi - lo] = bk[lo:hi]
            at[g] += hi - lo
    return starts, fj, fk


def _make_table(bones, sentinel, bone_count):
    """(dense, table, P): the bone pairs (j < k) that some row of ``bones`` holds, numbered
    0 .. P - 1 in code order (code j * B + k); the table is dense (B^2 ints, P where no row holds
    the pair) when B^2 <= 2^24, else the sorted distinct codes."""
    count = (bones < sentinel).sum(axis=1)
    m = bones.shape[1]
    dense = bone_count**2 <= 1 << 24
    seen = np.zeros(bone_count**2 if dense else 0, bool)
    parts = []
    for q in range(1, m):
        has = np.flatnonzero(count > q)
        if not len(has):
            break
        for p in range(q):
            code = bones[has, p] * bone_count + bones[has, q]
            if dense:
                seen[code] = True
            else:
                parts.append(np.unique(code))
    if dense:
        codes = np.flatnonzero(seen)
        table = np.full(bone_count**2, len(codes), np.int64)
        table[codes] = np.arange(len(codes))
        return True, table, len(codes)
    codes = np.unique(np.concatenate(parts)) if parts else np.empty(0, np.int64)
    return False, codes, len(codes)


# Pruning groups by s = w_j + w_k: the bound |x| >= s_a,min s_b,min |t - u| holds per group.
_S_LEVELS = np.array([0.25, 0.5, 0.75, 0.9])


class _Pair:
    """One bone pair's vertices (columns aj, ak: their (w_j, w_k); ``a_inv`` the entry of each of
    ``rows``, None: one each) and triangles (columns bj, bk, and F (t, 4) = w_tj w_tk (A c, A)).

    ``plan`` is the Chebyshev plan (:func:`_chebyshev_plan`, made here once) or None; only for
    the direct sum are equal rows merged and the triangles sorted by (s-group, t) (``t``,
    ``groups``): interpolation costs the same per point whether points repeat or not, and the
    rows of both sides are already distinct over the whole mesh. ``chebyshev=False``: no plan
    (the recompute pass, which sums every term directly)."""

    __slots__ = ("aj", "ak", "a_inv", "rows", "bj", "bk", "F", "t", "groups", "g", "plan")

    def __init__(self, a_rows, aj, ak, bj, bk, F, sigma, chebyshev=True):
        """aj, ak (n,) the vertices' (w_j, w_k); bj, bk (t,) the triangles'; F (t, 4) their (A c, A)."""
        F *= (bj * bk)[:, None]
        self.rows, self.aj, self.ak, self.a_inv, self.bj, self.bk, self.F = a_rows, aj, ak, None, bj, bk, F
        self.t = self.groups = None
        self.g = F[:, 3].sum()  # sum_t w_tj w_tk A_t, for the pruning bound
        self.plan = _chebyshev_plan(self, sigma) if chebyshev else None
        if self.plan is not None or not chebyshev:
            return
        first, inv = _unique_rows(np.stack([aj, ak], axis=1))
        self.aj, self.ak, self.a_inv = aj[first], ak[first], inv
        first, inv = _unique_rows(np.stack([bj, bk], axis=1))
        Fm = np.stack([np.bincount(inv, weights=F[:, c], minlength=len(first)) for c in range(4)], axis=1)
        bj, bk = bj[first], bk[first]
        s = bj + bk
        t = bk / s
        group = np.searchsorted(_S_LEVELS, s, side="right")
        order = np.lexsort((t, group))
        self.bj, self.bk, self.F, self.t = bj[order], bk[order], Fm[order], t[order]
        s, group = s[order], group[order]
        cut = np.flatnonzero(np.diff(group)) + 1
        starts, ends = np.concatenate([[0], cut]), np.concatenate([cut, [len(group)]])
        self.groups = [(int(lo), int(hi), float(s[lo:hi].min())) for lo, hi in zip(starts, ends) if hi > lo]

    def work(self):
        return len(self.aj) * len(self.bj)


#: Interpolation error (of a Gaussian, max 1) that the Chebyshev node rule below stays under, per
#: dimension (checked in the tests on a dense sample of centres and widths).
CHEB_EPS = 1e-14
_CHEB_MAX_RATIO = 14.0
# Below this ratio a box side takes one node: the kernel varies across it by at most 0.86 x the
# ratio (the largest slope of exp(-z^2)), which is then within CHEB_EPS.
_FLAT = CHEB_EPS / 0.86
# Points interpolated at once (the temporaries are this times 4 x nodes per side; 4096 keeps them
# in the cache: measured 1.2-1.5x faster than 16384 here).
_CHEB_CHUNK = 4096


def _cheb_count(ratio):
    """Chebyshev nodes for a Gaussian exp(-(x/w)^2) on an interval of ``ratio`` widths."""
    return 1 if ratio <= 0 else int(math.ceil(5.1 * ratio + 14))


def _cheb_nodes(lo, hi, n):
    if n == 1:
        return np.array([0.5 * (lo + hi)])
    return 0.5 * (lo + hi) - 0.5 * (hi - lo) * np.cos((2 * np.arange(n) + 1) * np.pi / (2 * n))


def _lagrange_t(nodes, x):
    """(n, len(x)) barycentric Lagrange basis of Chebyshev first-kind ``nodes`` at ``x``, one row
    per node (the layout of the bind's products)."""
    n = len(nodes)
    if n == 1:
        return np.ones((1, len(x)))
    w = (-1.0) ** np.arange(n) * np.sin((2 * np.arange(n) + 1) * np.pi / (2 * n))
    basis = np.subtract.outer(nodes, x)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(-w[:, None], basis, out=basis)  # w_p / (x - node_p)
        total = np.ones(n) @ basis
        basis *= 1.0 / total  # one division per point, not per node
    bad = ~np.isfinite(total)  # x on a node: that node's basis function is 1, the others 0
    if bad.any():
        basis[:, bad] = np.subtract.outer(nodes, x[bad]) == 0
    return basis


def _lagrange(nodes, x):
    """(len(x), n) barycentric Lagrange basis of Chebyshev first-kind ``nodes`` at ``x`` (the
    tests' reference form; the bind evaluates the same interpolant through :func:`_basis`)."""
    return _lagrange_t(nodes, x).T


def _cheb_polys(lo, hi, n, x):
    """(n, len(x)): the Chebyshev polynomials T_0 .. T_n-1 at ``x`` mapped from [lo, hi] to
    [-1, 1], by the three-term recurrence (no division; stable on [-1, 1])."""
    t = np.empty((n, len(x)))
    t[0] = 1.0
    if n > 1:
        np.subtract(x, 0.5 * (lo + hi), out=t[1])
        t[1] *= 2.0 / (hi - lo)  # n > 1 only for boxes of some length (see _chebyshev_plan)
        twice = 2.0 * t[1]
        for k in range(2, n):
            np.multiply(twice, t[k - 1], out=t[k])
            t[k] -= t[k - 2]
    return t


@functools.lru_cache(maxsize=128)
def _cheb_to_nodes(n):
    """(n, n) M with the Lagrange basis of the n first-kind nodes of :func:`_cheb_nodes` equal to
    ``_cheb_polys(...).T @ M``: l_p(x) = sum_k (2 - [k = 0]) / n T_k(x_p) T_k(x), the discrete
    orthogonality of T_k at those nodes (x_p = -cos((2p + 1) pi / 2n), T_k(x_p) =
    cos(k (pi - (2p + 1) pi / 2n))). Read-only (cached)."""
    theta = (2 * np.arange(n) + 1) * np.pi / (2 * n)
    m = np.cos(np.arange(n)[:, None] * (np.pi - theta[None, :])) * (2.0 / n)
    m[0] *= 0.5
    m.setflags(write=False)
    return m


# Up to this many nodes a side, the bind evaluates the interpolant in the polynomial form (no
# division per point and node; its rounding stays under CHEB_EPS there, checked in the tests:
# 6e-15 at 29 nodes, but 2.4e-14 at 86), beyond it in the barycentric form.
_POLY_MAX = 29


def _basis(lo, hi, n, x):
    """(B (n, len(x)), M (n, n)) with ``B.T @ M`` the Lagrange basis of the n Chebyshev nodes on
    [lo, hi] at ``x``: the polynomials T_k and :func:`_cheb_to_nodes` for n <= _POLY_MAX, else the
    barycentric basis itself and None (the identity)."""
    if n <= _POLY_MAX:
        return _cheb_polys(lo, hi, n, x), _cheb_to_nodes(n)
    return _lagrange_t(_cheb_nodes(lo, hi, n), x), None


def _lebesgue(n):
    return 1.0 if n == 1 else 2.0 / math.pi * math.log(n + 1) + 1.0


def _coords(wj, wk, polar):
    """Interpolation coordinates (two columns) of (w_j, w_k) entries: themselves, or (polar)
    (s, w_k / s), s = w_j + w_k > 0 (both weights of a pair entry are positive)."""
    if not polar:
        return wj, wk
    s = wj + wk
    return s, wk / s


def _chebyshev_plan(pair, sigma, force=False, systems=(False, True)):
    """(n1, n2, n3, n4, polar) of the two-sided interpolation, or None when direct is cheaper
    (``force``: whenever the node rule allows it, for the tests; ``systems``: the polar flags tried).

    Two coordinate systems, the cheaper is taken: the weights (w_j, w_k) themselves, where
    x = a_j b_k - a_k b_j is linear in each coordinate with coefficient the other side's
    opposite weight; or (s, u) = (w_j + w_k, w_k / s) and (s_b, t), where x = s_a s_b (t - u)
    has coefficient s_a s_b along u and t and s_b (t - u) (s_a (t - u)) along s_a (s_b). A joint
    whose weights run from (1, 0) to (0, 1) is a long box in the first and a thin one in the
    second. Along each coordinate, with the others fixed, the kernel is a Gaussian whose rate
    over the box is at most ``ratio`` = box length x the largest coefficient / sigma, which is
    what the node rule of :func:`_cheb_count` is for."""
    n_a, n_b = len(pair.aj), len(pair.bj)
    if not n_a or not n_b:
        return None
    best = None
    for polar in systems:
        # ranges per column: reductions over contiguous 1-D arrays (an axis-0 reduction of an
        # (n, 2) array is about 25x slower)
        ca, cb = _coords(pair.aj, pair.ak, polar), _coords(pair.bj, pair.bk, polar)
        lo_a, hi_a = np.array([c.min() for c in ca]), np.array([c.max() for c in ca])
        lo_b, hi_b = np.array([c.min() for c in cb]), np.array([c.max() for c in cb])
        ra, rb = hi_a - lo_a, hi_b - lo_b
        if polar:
            reach = max(abs(hi_b[1] - lo_a[1]), abs(hi_a[1] - lo_b[1]))  # the largest |t - u|
            ss = hi_a[0] * hi_b[0]
            ratios = (ra[0] * hi_b[0] * reach, ra[1] * ss, rb[0] * hi_a[0] * reach, rb[1] * ss)
        else:
            ratios = (ra[0] * hi_b[1], ra[1] * hi_b[0], rb[0] * hi_a[1], rb[1] * hi_a[0])
        ratios = [r / sigma for r in ratios]
        if max(ratios) > _CHEB_MAX_RATIO:
            continue
        lengths = (ra[0], ra[1], rb[0], rb[1])
        scales = (max(abs(lo_a[0]), abs(hi_a[0])), max(abs(lo_a[1]), abs(hi_a[1])),
                  max(abs(lo_b[0]), abs(hi_b[0])), max(abs(lo_b[1]), abs(hi_b[1])))
        counts = []
        for r, length, scale in zip(ratios, lengths, scales):
            if r <= _FLAT:  # one node: a Gaussian's slope is at most 0.86 per width
                counts.append(1)
            elif length < 1e-6 * scale:  # nodes this close would be a few float steps apart
                break
            else:
                counts.append(_cheb_count(r))
        if len(counts) < 4:
            continue
        n1, n2, n3, n4 = counts
        na, nb = n1 * n2, n3 * n4
        # an exp costs about as much as 4 multiply-adds inside a matrix product (measured here)
        cost = na * nb + 0.25 * (n_a * na + n_b * nb)
        if best is None or cost < best[0]:
            best = (cost, (n1, n2, n3, n4, polar))
    if best is None:
        return None
    return best[1] if force or best[0] < 0.5 * n_a * n_b else None


def _chebyshev_sums(pair, inv_sigma2, plan, progress_step=lambda amount: None):
    """Two-sided Chebyshev interpolation of the kernel: the triangles' F is moved to a tensor
    grid in (w_tj, w_tk), the kernel is evaluated between the two grids, and the result is
    interpolated to the vertices. Returns (sums (n, 4), error factor per unit of sum_t F_t).

    Both sides work in the Chebyshev polynomial basis (T_k at each point, :func:`_cheb_polys`)
    and go to the node values with the small matrices of :func:`_cheb_to_nodes`: the same
    interpolant as the Lagrange form, at the cost of matrix products only."""
    n1, n2, n3, n4, polar = plan
    a0, a1 = _coords(pair.aj, pair.ak, polar)
    b0, b1 = _coords(pair.bj, pair.bk, polar)
    F = pair.F
    n_a, n_b = len(a0), len(b0)
    box = [(c.min(), c.max()) for c in (a0, a1, b0, b1)]
    g1, g2, h3, h4 = (_cheb_nodes(lo, hi, k) for (lo, hi), k in zip(box, plan[:4]))
    # W'[k, c, l] = sum_t B3_k(t) B4_l(t) F[t, c] (B: see _basis), in chunks of triangles (bounded
    # memory): one (n3, chunk) @ (chunk, 4 n4) product a chunk; then W = M3^T W' M4 at the nodes
    wpoly = np.zeros((n3, 4 * n4))
    chunk = min(_CHEB_CHUNK, n_b)
    buf = np.empty((4, n4, chunk))
    for s in range(0, n_b, chunk):
        t3, m3 = _basis(*box[2], n3, b0[s : s + chunk])
        t4, m4 = _basis(*box[3], n4, b1[s : s + chunk])
        size = t3.shape[1]
        tmp = buf[:, :, :size]
        np.multiply(t4[None], F[s : s + size].T[:, None, :], out=tmp)
        wpoly += t3 @ tmp.reshape(4 * n4, size).T
        progress_step(n_a * size // 2)  # half of the pair's work units for the triangle side
    wpoly = wpoly.reshape(n3, 4, n4)
    if m3 is not None:
        wpoly = (m3.T @ wpoly.reshape(n3, 4 * n4)).reshape(n3, 4, n4)
    if m4 is not None:
        wpoly = wpoly @ m4
    wgrid = np.ascontiguousarray(wpoly.transpose(0, 2, 1)).reshape(n3 * n4, 4)  # row p n4 + q
    aj = np.repeat(g1, n2)
    ak = np.tile(g2, n1)
    bj = np.repeat(h3, n4)
    bk = np.tile(h4, n3)
    if polar:  # x = s_a s_b (t - u)
        x = np.subtract.outer(-ak, -bk)
        x *= np.multiply.outer(aj, bj)
    else:  # x = a_j b_k - a_k b_j
        x = np.multiply.outer(aj, bk)
        x -= np.multiply.outer(ak, bj)
    np.multiply(x, x, out=x)
    np.multiply(x, -inv_sigma2, out=x)
    np.exp(x, out=x)
    grid = (x @ wgrid).reshape(n1, n2, 4)  # the pair sums at the vertex-side nodes
    # in the bases of the vertex side, laid out (4 n2, n1): G'[c l, k]
    m1, m2 = _basis(*box[0], n1, a0[:1])[1], _basis(*box[1], n2, a1[:1])[1]
    if m1 is not None:
        grid = (m1 @ grid.reshape(n1, n2 * 4)).reshape(n1, n2, 4)
    grid = grid.transpose(0, 2, 1)  # (k, c, q)
    if m2 is not None:
        grid = grid @ m2.T
    gpoly = np.ascontiguousarray(grid.transpose(1, 2, 0)).reshape(4 * n2, n1)
    sums = np.empty((4, n_a))
    chunk = min(_CHEB_CHUNK, n_a)
    buf = np.empty((4 * n2, chunk))
    for s in range(0, n_a, chunk):
        t1, _ = _basis(*box[0], n1, a0[s : s + chunk])
        t2, _ = _basis(*box[1], n2, a1[s : s + chunk])
        size = t1.shape[1]
        tmp = buf[:, :size]
        np.matmul(gpoly, t1, out=tmp)  # one product for the 4 components
        tmp = tmp.reshape(4, n2, size)
        tmp *= t2[None]
        np.sum(tmp, axis=1, out=sums[:, s : s + size])
        progress_step(size * n_b - size * n_b // 2)
    sums = sums.T  # (n, 4), each column contiguous
    lam = [_lebesgue(k) for k in plan[:4]]
    factor = CHEB_EPS * ((1 + lam[0]) + lam[0] * lam[1] * (1 + lam[2]))
    return sums, factor


def _pair_sums(pair, inv_sigma2, window, progress_step, visited, sigma=None):
    """(n, 4): for each distinct (w_j, w_k), sum_t exp(-x^2/sigma^2) F_t, and the bound factor
    e (the result is within e * sum_t F_t of the exact sum, per component, for |c| <= 1).

    ``window`` None: every term, exactly (e = 0). Otherwise the cheaper of: Chebyshev
    interpolation (:func:`_chebyshev_sums`), or the direct sum pruned to the window X: a block
    of vertices (u in [u0, u1], s_a >= sa) skips, in a triangle group with s_b >= sb, the t
    outside [u0 - X / (sa sb), u1 + X / (sa sb)], where |x| = s_a s_b |t - u| > X
    (e = PRUNE_EPS). ``visited[0]`` counts the kernel evaluations."""
    F = pair.F
    n, nt = len(pair.aj), len(pair.bj)
    out = np.zeros((n, 4))
    if not nt or not n:
        return out, 0.0
    if window is not None:
        plan = pair.plan
        if plan is not None:
            sums, factor = _chebyshev_sums(pair, inv_sigma2, plan, progress_step)
            visited[0] += plan[0] * plan[1] * plan[2] * plan[3]
            return sums, factor
    s_a = pair.aj + pair.ak
    u = pair.ak / s_a
    order = np.lexsort((u, np.searchsorted(_S_LEVELS, s_a, side="right")))
    # blocks of vertices adjacent in (s-group, u): narrow t-windows (at most ~32 blocks, or _BLOCK terms)
    step = max(1, min(_BLOCK // nt, max(8, -(-n // 32))))
    for s in range(0, n, step):
        idx = order[s : s + step]
        if window is None:
            spans = [(0, nt)]
        else:
            ub, u0, u1 = s_a[idx].min(), u[idx].min(), u[idx].max()
            spans = []
            for glo, ghi, sb in pair.groups:
                reach = window / (ub * sb)
                lo = glo + int(np.searchsorted(pair.t[glo:ghi], u0 - reach, side="left"))
                hi = glo + int(np.searchsorted(pair.t[glo:ghi], u1 + reach, side="right"))
                if hi > lo:
                    if spans and spans[-1][1] == lo:
                        spans[-1] = (spans[-1][0], hi)
                    else:
                        spans.append((lo, hi))
        aj, ak = pair.aj[idx], pair.ak[idx]
        total = np.zeros((len(idx), 4))
        for lo, hi in spans:
            x = np.multiply.outer(aj, pair.bk[lo:hi])
            x -= np.multiply.outer(ak, pair.bj[lo:hi])
            np.multiply(x, x, out=x)
            np.multiply(x, -inv_sigma2, out=x)
            np.exp(x, out=x)
            total += x @ F[lo:hi]
            visited[0] += len(idx) * (hi - lo)
        out[idx] = total
        progress_step(len(idx) * nt)
    return out, (0.0 if window is None else PRUNE_EPS)


class _Stopped(Exception):
    """Raised inside a helper thread of :func:`_accumulate` when the main thread has stopped."""


def _accumulate(jobs, n_rows, sigma, window, reporter, visited):
    """(U, 4) numerators (3) and denominators, (U,) pruning sums S over the pairs, and the
    number of terms (sum over the pairs of distinct vertex entries x triangle entries).

    ``jobs`` are (work, build): ``build()`` makes one pair's data, (pair, rows, inv) (``inv``:
    the pair entry of each of ``rows``, None: one each), and ``work`` is its planned share of the
    progress. The pairs are streamed: each is built, summed into the totals and let go before the
    next, so the memory is that of the totals plus one pair (per thread), whatever the number of
    pairs. They are shared out over up to ``_THREADS`` threads (largest first, each to the least
    loaded thread: the same split for the same input, so the result is deterministic); each
    thread sums into its own arrays, added in thread order at the end. Numpy releases the GIL in
    the large array operations that make up a pair. Only the calling thread reports progress
    (so a callback that raises, e.g. a cancel, raises here); the other threads then stop at
    their next step."""
    inv_sigma2 = 1.0 / (sigma * sigma)
    workers = max(1, min(_THREADS, len(jobs)))
    share = [[] for _ in range(workers)]
    load = [0] * workers
    for i in sorted(range(len(jobs)), key=lambda i: -jobs[i][0]):
        w = load.index(min(load))
        share[w].append(i)
        load[w] += jobs[i][0]
    stop = []

    def helper_step(amount):
        if stop:
            raise _Stopped
        reporter.add(amount)

    def work(w, step):
        acc = np.zeros((5, n_rows))  # per row: the numerator (3), the denominator, S
        count = [0, 0]  # kernel evaluations, terms
        for i in sorted(share[w]):
            planned, build = jobs[i]
            pair, rows, inv = build()
            done = [0]

            def pair_step(amount, done=done):
                done[0] += amount
                step(amount)

            sums, factor = _pair_sums(pair, inv_sigma2, window, pair_step, count, sigma)
            if planned > done[0]:
                step(planned - done[0])  # the plan counted entries before merging equal ones
            count[1] += pair.work()
            prod = pair.aj * pair.ak
            # rows are distinct within a pair: plain fancy-index adds are exact; one column at a
            # time (1-D fancy indexing is several times faster than on (n, 4) rows)
            for c in range(5):
                col = sums[:, c] * prod if c < 4 else (factor * pair.g) * prod
                acc[c][rows] += col if inv is None else col[inv]
            del pair, sums
        return acc, count

    # Threads of their own (once per bind), not the shared pool: a pool inherited by a forked
    # process has no threads behind it.
    helpers = []
    for w in range(1, workers):
        box = []

        def target(w=w, box=box):
            try:
                box.append(work(w, helper_step))
            except BaseException as exc:  # re-raised in the calling thread
                box.append(exc)

        helpers.append((threading.Thread(target=target, name=f"dqskin-cor-{w}", daemon=True), box))
        helpers[-1][0].start()
    try:
        results = [work(0, reporter.work)]
    except BaseException:
        stop.append(True)
        for thread, _ in helpers:
            thread.join()
        raise
    for thread, box in helpers:
        thread.join()
        if isinstance(box[0], BaseException):
            raise box[0]
        results.append(box[0])
    acc = results[0][0]
    for r in results[1:]:
        acc += r[0]
    visited[0] += sum(r[1][0] for r in results)
    return acc[:4].T, acc[4], sum(r[1][1] for r in results)


# ------------------------------------------------------------------------------------------------
# Public: the bind
# ------------------------------------------------------------------------------------------------


def triangulate(loop_starts, loop_totals, loop_vertices):
    """Fan triangulation of polygons given as Blender's loop arrays.

    Polygon p has corners ``loop_vertices[loop_starts[p] : loop_starts[p] + loop_totals[p]]``;
    it becomes the triangles (v0, v_i, v_i+1), i = 1 .. n-2, in polygon order. Exact for
    convex polygons (every quad of a typical mesh); a concave n-gon's fan may overlap itself.

    Returns (T, 3) int64. Raises ValueError for polygons with fewer than 3 corners or loops
    outside ``loop_vertices``.
    """
    starts = np.asarray(loop_starts).astype(np.int64).ravel()
    totals = np.asarray(loop_totals).astype(np.int64).ravel()
    verts = np.asarray(loop_vertices).astype(np.int64).ravel()
    if starts.shape != totals.shape:
        raise ValueError(
            f"loop_starts and loop_totals must have the same length, got {starts.shape} and {totals.shape}"
        )
    if len(totals) and totals.min() < 3:
        raise ValueError("loop_totals: every polygon needs at least 3 corners")
    if len(starts) and (starts.min() < 0 or (starts + totals).max() > len(verts)):
        raise ValueError(f"loop_starts/loop_totals reach outside loop_vertices ({len(verts)} loops)")
    count = totals - 2
    poly = np.repeat(np.arange(len(starts)), count)
    first = np.cumsum(count) - count
    i = np.arange(int(count.sum())) - np.repeat(first, count) + 1
    base = starts[poly]
    return np.stack([verts[base], verts[base + i], verts[base + i + 1]], axis=1)


def rotation_centers(points, triangles, indices, weights, sigma=0.1, max_weight_distance=0.1, progress=None):
    """Rest-pose centres of rotation of every vertex (Le & Hodgins 2016), exactly the formula
    of the module docstring.

    Parameters
    ----------
    points : (N, 3) float
    triangles : (T, 3) int
        Corner indices (use :func:`triangulate` for quads and n-gons).
    indices, weights : (N, k) int and (N, k) float >= 0
        Influences; 0-weight slots are ignored (their index may be anything); normalised per
        vertex.
    sigma : float > 0
        Width of the similarity's Gaussian (the paper's 0.1).
    max_weight_distance : float > 0 or None
        Subdivide until every edge's weight distance is at most this; None: no subdivision.
    progress : callable(fraction) or None
        Called with increasing fractions in (0, 1], the last call with 1.0. An exception it
        raises (e.g. a cancel) stops the work and propagates.

    Returns
    -------
    (N, 3) float64 centres; a vertex with zero denominator (one bone, or no weight) keeps its
    own position.

    Raises
    ------
    ValueError
        Naming the argument: wrong shapes or dtypes, NaN/Inf, negative weights, corner or bone
        indices out of range, sigma not > 0, a max_weight_distance not > 0 (or one so small
        that the subdivision would exceed 5e7 triangles), progress not callable.
    """
    points, triangles, indices, weights = _check_bind(
        points, triangles, indices, weights, sigma, max_weight_distance, progress
    )
    return _bind(points, triangles, indices, weights, sigma, max_weight_distance, progress)[0]


def _bind(points, triangles, indices, weights, sigma, max_weight_distance, progress):
    """rotation_centers on checked input; also returns counts of the work (``stats``)."""
    reporter = _Progress(progress)
    n = len(points)
    centers = points.copy()
    stats = dict(rows=0, triangle_rows=0, subdivided=0, pairs=0, terms=0, visited=0, redone=0)
    if n == 0 or len(triangles) == 0 or indices.shape[1] < 2:
        reporter.finish()
        return centers, stats
    bone_count = int(indices[weights > 0].max()) + 1 if (weights > 0).any() else 1
    sentinel = bone_count

    # 1. Distinct weight rows: identical rows have identical centres.
    vb, vw = _sparse_rows(indices, weights, sentinel)
    first, rid = _unique_rows(np.concatenate([vb.astype(np.float64), vw], axis=1))
    ub, uw = vb[first], vw[first]
    reporter.step(0.02)

    # 2. Triangles: merge those whose corners have the same rows (sorted), subdivide the rest.
    tri_rows = rid[triangles]
    tri_sorted = np.sort(tri_rows, axis=1)
    qfirst, qinv = _unique_rows(tri_sorted)
    q_rows = tri_sorted[qfirst]
    origin = 0.5 * (points.min(axis=0) + points.max(axis=0))  # centroids relative to the bbox centre
    area, centroid = _area_centroid(points[triangles] - origin)
    row_bones, row_weights, row_f = [], [], []
    n_q = len(q_rows)
    split_q = np.zeros(n_q, bool)
    q_spread = np.zeros(n_q)
    for s in range(0, n_q, _TRI_CHUNK):
        qb, qcw = _local_weights(q_rows[s : s + _TRI_CHUNK], ub, uw, sentinel)
        if max_weight_distance is not None:
            d = np.stack([np.linalg.norm(qcw[:, a] - qcw[:, b], axis=1) for a, b in _EDGES], axis=1)
            split_q[s : s + len(qb)] = d.max(axis=1) > max_weight_distance
            q_spread[s : s + len(qb)] = d.max(axis=1)
        keep = ~split_q[s : s + len(qb)]
        row_bones.append(qb[keep])
        row_weights.append(qcw[keep].sum(axis=1) / 3.0)
        row_f.append(np.flatnonzero(keep) + s)  # placeholder: the triple ids, filled below
        reporter.step(0.02 + 0.06 * min(1.0, (s + _TRI_CHUNK) / n_q))
    whole = ~split_q[qinv]
    f_q = np.zeros((n_q, 4))
    for c in range(3):
        f_q[:, c] = np.bincount(qinv[whole], weights=(area * centroid[:, c])[whole], minlength=n_q)
    f_q[:, 3] = np.bincount(qinv[whole], weights=area[whole], minlength=n_q)
    row_f = [f_q[ids] for ids in row_f]
    split_t = np.flatnonzero(~whole)
    if len(split_t):
        # bisection at most doubles the count per halving of the weight spread (about)
        expected = float(np.sum(2.0 * (q_spread[qinv[split_t]] / max_weight_distance) ** 2))
        if expected > _MAX_SUBDIVIDED:
            raise ValueError(
                f"max_weight_distance={max_weight_distance} would subdivide the mesh into about "
                f"{expected:.3g} triangles; use a larger value (the paper's 0.1) or None"
            )
    for s in range(0, len(split_t), _TRI_CHUNK):
        ts = split_t[s : s + _TRI_CHUNK]
        bones_t, cw_t = _local_weights(tri_rows[ts], ub, uw, sentinel)
        owner, pos, cw = _subdivide(points[triangles[ts]] - origin, cw_t, max_weight_distance)
        a_c, c_c = _area_centroid(pos)
        row_bones.append(bones_t[owner])
        row_weights.append(cw.sum(axis=1) / 3.0)
        row_f.append(np.concatenate([a_c[:, None] * c_c, a_c[:, None]], axis=1))
        reporter.step(0.08 + 0.04 * min(1.0, (s + _TRI_CHUNK) / len(split_t)))
    m = max(x.shape[1] for x in row_bones)
    tb = np.concatenate([np.pad(x, ((0, 0), (0, m - x.shape[1])), constant_values=sentinel) for x in row_bones])
    tw = np.concatenate([np.pad(x, ((0, 0), (0, m - x.shape[1]))) for x in row_weights])
    tf = np.concatenate(row_f)
    del row_bones, row_weights, row_f
    reporter.step(0.12)

    # 3. Per bone pair: the vertices and the triangles that hold both bones, as flat indices
    # into the rows (8 bytes an entry); each pair's data is made from them when it is summed.
    table = _make_table(ub, sentinel, bone_count)
    vstart, vfj, vfk = _pair_index(ub, sentinel, bone_count, table)
    tstart, tfj, tfk = _pair_index(tb, sentinel, bone_count, table)
    del tb
    uw_flat, tw_flat = uw.ravel(), tw.ravel()
    mv, mt = ub.shape[1], tw.shape[1]
    live = [g for g in range(len(vstart) - 1) if vstart[g + 1] > vstart[g] and tstart[g + 1] > tstart[g]]
    sig = float(sigma)

    def build(g, only=None):
        fj, fk = vfj[vstart[g] : vstart[g + 1]], vfk[vstart[g] : vstart[g + 1]]
        rows = (fj // mv).astype(np.intp)
        if only is not None:
            sel = only[rows]
            fj, fk, rows = fj[sel], fk[sel], rows[sel]
        bj, bk = tfj[tstart[g] : tstart[g + 1]], tfk[tstart[g] : tstart[g + 1]]
        f = np.take(tf, bj // mt, axis=0)
        pair = _Pair(rows, uw_flat[fj], uw_flat[fk], tw_flat[bj], tw_flat[bk], f, sig, only is None)
        return pair, rows, pair.a_inv

    def sizes(g):
        return int(vstart[g + 1] - vstart[g]), int(tstart[g + 1] - tstart[g])

    jobs = [(sizes(g)[0] * sizes(g)[1], lambda g=g: build(g)) for g in live]
    reporter.step(0.15)

    window = sig * math.sqrt(math.log(1.0 / PRUNE_EPS))
    reporter.plan(0.15, 0.97, sum(j[0] for j in jobs))
    visited = [0]
    acc, bound, terms = _accumulate(jobs, len(ub), sig, window, reporter, visited)

    # 4. Vertices whose pruned weight could matter at 1e-10: again without pruning, pair by pair
    # (each pair's data made again, for the flagged vertices only).
    redo = bound > _PRUNE_TOL * acc[:, 3]
    if redo.any():
        jobs = []
        for g in live:
            count = int(np.count_nonzero(redo[vfj[vstart[g] : vstart[g + 1]] // mv]))
            if count:
                jobs.append((count * sizes(g)[1], lambda g=g: build(g, redo)))
        reporter.plan(0.97, 0.99, sum(j[0] for j in jobs))
        again, _, _ = _accumulate(jobs, len(ub), sig, None, reporter, visited)
        acc[redo] = again[redo]

    den = acc[:, 3]
    ok = den > 0
    row_centers = np.zeros((len(ub), 3))
    row_centers[ok] = acc[ok, :3] / den[ok, None] + origin
    has = ok[rid]
    centers[has] = row_centers[rid[has]]
    stats.update(
        rows=len(ub), triangle_rows=len(tw), subdivided=int(len(split_t)), pairs=len(live),
        terms=int(terms), visited=int(visited[0]), redone=int(redo.sum()),
    )
    reporter.finish()
    return centers, stats


class _Progress:
    """Calls ``progress`` with increasing fractions (at most about 200 calls), then 1.0."""

    def __init__(self, callback):
        self.callback = callback
        self.last = 0.0
        self.lo = self.hi = 0.0
        self.total = 1
        self.done = 0

    def step(self, fraction):
        fraction = min(float(fraction), 0.999)
        if self.callback is not None and fraction >= self.last + 0.005:
            self.last = fraction
            self.callback(fraction)

    def plan(self, lo, hi, total):
        self.lo, self.hi, self.total, self.done = lo, hi, max(1, total), 0

    def add(self, amount):
        """Count work done (any thread); only :meth:`work` calls the callback."""
        self.done += amount

    def work(self, amount):
        self.done += amount
        self.step(self.lo + (self.hi - self.lo) * min(1.0, self.done / self.total))

    def finish(self):
        if self.callback is not None:
            self.callback(1.0)


# ------------------------------------------------------------------------------------------------
# Public: the per-frame kernel
# ------------------------------------------------------------------------------------------------


def cor(layout, points, centers, deform, rest, normals=None, *, out=None, normals_out=None):
    """Centers-of-Rotation skinning of one frame (the module docstring gives the formula).

    Parameters
    ----------
    layout : dqskin.core.skinning.SkinLayout
    points : (N, 3) float32 rest positions, in the space of ``deform`` and ``rest``
    centers : (N, 3) float, from :func:`rotation_centers` (same space), or, faster, what
        :func:`prepare_centers` made of them for this layout once per bind. An array is
        prepared on its first use and kept with the layout while its values stay the same
        (compared each call: a changed array is never skinned with the old centres).
    deform, rest : (B, 4, 4) float, as for :func:`dqskin.core.skinning.dqs`
    normals : (N, 3) float32, optional rest normals
    out, normals_out : (N, 3) float32 C-contiguous arrays, optional

    Returns
    -------
    points (N, 3) float32 and normals (N, 3) float32 unit (or None), like ``dqs``.
    """
    prepared = skinning._prepare(layout, points, normals, out, normals_out)
    centers = _prepared_centers(layout, centers)
    points = prepared[0]
    offsets = centers.offsets(points)  # p - p*, kept while the rest positions stay the same
    deform = checks.matrices(deform, "deform", layout.bone_count)
    frame = kernels.DqsFrame(layout, deform, bone_dual_quats(deform, rest))
    blender, signed, quat = kernels.cor_tables(frame)
    want = normals is not None

    def body(ws, c, s, e, k, dst, ndst):
        if k == 1:  # one bone per vertex: p* = p, so v' is LBS
            kernels.load_points(ws, layout, points, s, e)
            kernels.lbs_chunk(ws, layout, c, frame.lbs, s, e, k, want, dst, ndst)
        else:
            flip = frame.flips[c]
            table = blender if flip else signed
            kernels.cor_chunk(ws, layout, c, table, quat, flip, s, e, k, want, dst, ndst, centers, offsets)

    return skinning._execute(layout, prepared, body, "cor", load_points=False)  # cor_chunk reads p - p*


def prepare_centers(layout, centers):
    """The per-bind form of ``centers`` (N, 3) that :func:`cor` reads for ``layout`` (a
    :class:`dqskin.core.kernels.CorCenters`): the centres as float32 rows in the layout's
    processing order and the dense weights divided by each vertex's total weight. Make it once,
    when the centres are computed or loaded, and pass it to :func:`cor` in their place: a frame
    then neither converts nor compares them. It belongs to this layout only.

    Raises ValueError for a wrong shape, a non-numeric array, NaN or Inf (or values beyond float32).
    """
    skinning._check_layout(layout)
    return kernels.CorCenters(layout, _checked_centers(layout, centers))


def _checked_centers(layout, centers):
    n = layout.vertex_count
    centers = np.asarray(centers)
    if centers.shape != (n, 3) or not np.issubdtype(centers.dtype, np.number):
        raise ValueError(f"centers must be a numeric array of shape ({n}, 3), got {centers.shape}")
    centers32 = np.ascontiguousarray(centers, dtype=np.float32)
    if len(centers32) and not math.isfinite(float(centers32.sum(dtype=np.float64))):  # one pass, no temporary
        raise ValueError("centers contain NaN or Inf (or values beyond float32)")
    return centers32


def _prepared_centers(layout, centers):
    """``centers`` as a :class:`~dqskin.core.kernels.CorCenters` of ``layout``."""
    if isinstance(centers, kernels.CorCenters):
        if centers.layout() is not layout:
            raise ValueError("centers were prepared for another layout; call prepare_centers(layout, centers)")
        return centers
    n = layout.vertex_count
    arr = np.asarray(centers)
    kept = kernels.CorCenters.kept.get(layout)
    if kept is not None and arr.shape == (n, 3):
        copy, made = kept
        same = arr is copy or np.array_equal(arr if arr.dtype == np.float32 else arr.astype(np.float32), copy)
        if same:
            return made
    centers32 = _checked_centers(layout, arr)
    made = kernels.CorCenters(layout, centers32)
    kernels.CorCenters.kept[layout] = (centers32.copy(), made)
    return made

