# SPDX-License-Identifier: GPL-3.0-or-later
"""The per-chunk kernels of LBS, DQS, their blend and DQS's blended rotations (numpy only).

Contract: a kernel works on one chunk ``c`` of a :class:`~dqskin.core.layout.SkinLayout`,
vertices ``s..e`` of the layout's processing order with ``k`` slots, in structure-of-arrays
float32: the chunk's points sit in ``ws.p5`` and normals in ``ws.n5`` (a :class:`Workspace`,
rows x, y, z, x, y so that cross products are slices), and the kernel writes ``dst`` (3, n) and
``ndst`` (3, n) (``ndst`` only when ``want_normals``). Per frame, the bones enter as one small
float32 table ``(B, rows)`` made once:

- :func:`lbs_table` ``(B, 12)``: each bone's 3×4 deform matrix, column-major;
- :func:`dqs_table` ``(B, 8)`` or, with scaled bones, ``(B, 33)``: quaternion (``_Q``), dual part
  (``_D``), pivot map (``_K``, the scale pivot moved to the vertex: dual += K (p, 1)) and 3×3
  scale matrix (``_S``, normals only); :func:`signed_table` gives each bone its hemisphere sign.

Per slot, a kernel gathers whole table rows of its bones and transposes them once; where the
layout has a dense weight matrix for the chunk and no sign test is needed, the weighted sum is
one matrix product ``table[bones].T @ W`` instead (:func:`_weighted_sum`: one einsum for up to 7
bones, else in column blocks that OpenBLAS runs on the calling thread). :class:`DqsFrame` bundles a pose's tables.

Centers of Rotation (:func:`cor_chunk`) also reads per-bind data, :class:`CorCenters` (the centres
in processing order, the dense weights divided by the total weight, ``p - p*`` for the last rest
positions), made once by :func:`dqskin.core.cor.prepare_centers`. Its dense sum is 16 rows a vertex
(quaternion 4, LBS matrix 12) against DQS's 8; the rest of it does less than DQS's (no point gather,
no dual part).
Nothing here checks input: :mod:`dqskin.core.skinning` has done that.
"""

import weakref

import numpy as np

__all__ = [
    "Workspace",
    "DqsFrame",
    "lbs_table",
    "dqs_table",
    "signed_table",
    "lbs_chunk",
    "dqs_chunk",
    "blend_chunk",
    "rotation_chunk",
    "CorCenters",
    "cor_tables",
    "cor_chunk",
    "load_points",
    "chunk_runner",
]

# Rows of the per-frame DQS bone table.
_Q = slice(0, 4)  # rotation quaternion (w, x, y, z)
_D = slice(4, 8)  # dual part (Blender's DualQuat.trans)
_K = slice(8, 24)  # pivot map: dual += K (p, 1); 4 blocks of 4 rows, one per (x, y, z, 1)
_S = slice(24, 33)  # 3x3 scale matrix, column-major (normals only)
_FLIPPED_ROWS = 24  # rows 0..23 take the sign-flipped weight, the scale rows the plain one


class Workspace:
    """Preallocated float32 buffers for one chunk of ``n`` vertices (one per thread)."""

    def __init__(self, n):
        f = np.float32
        self.n = n
        self.acc = np.empty((33, n), f)  # accumulated bone rows
        self.both = np.empty((45, n), f)  # blend: LBS's 12 and DQS's rows, summed together
        self.gat = np.empty((33, n), f)  # one slot's gathered bone rows
        self._rows = {}  # (n, rows) row-gather targets, by row count
        self.dot = np.empty(n, f)
        self.wgt = np.empty(n, f)
        self.len = np.empty(n, f)
        self.t4 = np.empty((4, n), f)
        self.t3 = np.empty((3, n), f)  # scratch
        self.t3b = np.empty((3, n), f)  # scratch
        self.t3c = np.empty((3, n), f)  # scratch
        self.p5 = np.empty((5, n), f)  # point as rows x, y, z, x, y (cross products by slicing)
        self.n5 = np.empty((5, n), f)
        self.v5 = np.empty((5, n), f)
        self.e5 = np.empty((5, n), f)
        self.c5 = np.empty((3, 5, n), f)  # three matrix columns, each as x, y, z, x, y
        self.res = np.empty((3, n), f)  # result before its final operation
        self.nrm = np.empty((3, n), f)
        self.points = np.empty((n, 3), f)  # sorted order: gathered input rows
        self.store = np.empty((4, n), f)  # sorted order: results before their scatter
        self.store_n = np.empty((3, n), f)
        self.factor = np.empty(n, f)
        self.lbs = np.empty((3, n), f)  # blend: the two complete skins
        self.dqs = np.empty((3, n), f)
        self.lbs_n = np.empty((3, n), f)
        self.dqs_n = np.empty((3, n), f)

    def rows(self, count):
        buf = self._rows.get(count)
        if buf is None:
            buf = self._rows[count] = np.empty((self.n, count), np.float32)
        return buf



class DqsFrame:
    """A pose's DQS tables for one layout: ``table`` (B, 8 or 33) with Blender's signs, ``signed``
    (hemisphere signs, for chunks without flips), ``flips`` (chunks,) bool (chunks that need the
    sign test), ``scaled`` (any bone takes the scale branch), ``lbs`` (B, 12) (the LBS table: a
    chunk whose vertices have one bone each takes that bone's matrix), ``quat`` and ``signed_quat``
    (B, 4) contiguous quaternion rows of ``table`` and ``signed`` (for :func:`rotation_chunk`).
    """

    def __init__(self, layout, deform, bones):
        self.table, self.scaled = dqs_table(bones)
        self.flips = layout._flip_chunks(bones.quat)
        self.signed = signed_table(self.table, layout._hemispheres(bones.quat), self.scaled)
        self.lbs = lbs_table(deform)
        self._quat = None

    def for_chunk(self, c):
        """The DQS table chunk c uses: Blender's signs where it tests, else the signed one."""
        return self.table if self.flips[c] else self.signed

    def quat_tables(self):
        """(quat, signed_quat): the tables' first 4 rows, contiguous (B, 4) float32."""
        if self._quat is None:
            self._quat = (np.ascontiguousarray(self.table[:, _Q]), np.ascontiguousarray(self.signed[:, _Q]))
        return self._quat


def dqs_table(bones):
    """float32 (B, rows) per-frame table of the DQS kernel, columns as ``_Q``, ``_D``, ``_K``, ``_S``."""
    b = len(bones)
    table = np.zeros((33, b), dtype=np.float64)
    table[_Q] = bones.quat.T
    table[_D] = bones.dual.T
    sc = bones.scaled
    if sc.any():
        # The pivot shift ½ q ⊗ (0, scale·p − p) is linear in (p, 1): K = ½ L(q) [S − I | s].
        q = bones.quat[sc]
        w, v = q[:, 0], q[:, 1:]
        lq = np.zeros((len(q), 4, 3))
        lq[:, 0, :] = -v
        lq[:, 1:, :] = w[:, None, None] * np.eye(3)
        lq[:, 1:, :] += np.stack(  # rows of [v]×: (v × u) = [v]× u
            [
                np.stack([np.zeros_like(w), -v[:, 2], v[:, 1]], axis=1),
                np.stack([v[:, 2], np.zeros_like(w), -v[:, 0]], axis=1),
                np.stack([-v[:, 1], v[:, 0], np.zeros_like(w)], axis=1),
            ],
            axis=1,
        )
        affine = bones.scale[sc][:, :3, :].copy()
        affine[:, :, :3] -= np.eye(3)
        k = 0.5 * lq @ affine  # (b', 4 dual components, 4 inputs)
        table[_K, sc] = k.transpose(2, 1, 0).reshape(16, -1)
    table[_S] = bones.scale[:, :3, :3].transpose(2, 1, 0).reshape(9, b)
    rows = 33 if sc.any() else 8
    # Stored bone-major (B, rows): a vertex gathers whole rows of its bones.
    return np.ascontiguousarray(table[:rows].T, dtype=np.float32), bool(sc.any())


def signed_table(table, sign, scaled):
    """``table`` with each bone's sign-flipped rows (all but the scale matrix) times its sign."""
    if (sign > 0).all():
        return table
    signed = table.copy()
    rows = _FLIPPED_ROWS if scaled else table.shape[1]
    signed[:, :rows] *= sign[:, None].astype(np.float32)
    return signed


def lbs_table(deform):
    """float32 (B, 12): the 3×4 deform matrices, column-major (3 entries per column)."""
    return np.ascontiguousarray(deform[:, :3, :4].transpose(0, 2, 1).reshape(-1, 12), dtype=np.float32)


# OpenBLAS runs a product on its own threads once m * n * k exceeds 65536 x GEMM_MULTITHREAD_THRESHOLD
# (4 by default): 262144. A chunk's weighted sum is such a product, and the chunks already run on
# dqskin's threads (core.threads): waking OpenBLAS's for every chunk cost up to 10x the product on
# this shared 2-core machine (load 7: a 100k-vertex frame spent 34 of its 41 ms waiting in them),
# while in column blocks below the threshold the product stays on the calling thread.
_BLAS_SERIAL = 262144


# Up to this many bones a chunk's weighted sum is one einsum, numpy's own loop: it never wakes
# OpenBLAS's threads, so it needs no column blocks, and it holds no GIL for the whole chunk (the
# blocked product's 2..4 calls each hand it back). Measured here for 8192-vertex chunks: 16 rows by
# 4..7 bones in 0.8..1.0 of the blocked product's time, 8 rows about the same; from 8 bones
# OpenBLAS is faster.
_EINSUM_BONES = 7


def _weighted_sum(rows, weights, out):
    """``out (r, n) = rows (r, u) @ weights (u, n)``: for u <= ``_EINSUM_BONES`` one einsum, else
    in equal column blocks small enough for OpenBLAS to run each on the calling thread."""
    r, u = rows.shape
    n = weights.shape[1]
    if u <= _EINSUM_BONES:
        np.einsum("rk,kn->rn", rows, weights, out=out)
        return
    step = max(64, _BLAS_SERIAL // max(1, r * u) // 64 * 64)
    if step >= n:
        np.matmul(rows, weights, out=out)
        return
    blocks = -(-n // step)  # as many blocks, of about equal width (a multiple of 64; the last one the
    width = -(-n // blocks)  # rest): no thin last block
    step = -(-width // 64) * 64
    for a in range(0, n, step):
        np.matmul(rows, weights[:, a : a + step], out=out[:, a : a + step])


# ------------------------------------------------------------------------------------------------
# Per-chunk kernels (structure of arrays, float32, preallocated buffers)
# ------------------------------------------------------------------------------------------------


def _load(ws, src, dst5, order, s, e):
    """Rows x, y, z, x, y of the chunk's vertices of ``src`` (AoS (N, 3)) into ``dst5`` (5, n)."""
    if order is None:
        np.copyto(dst5[0:3], src[s:e].T)
    else:
        np.take(src, order[s:e], axis=0, out=ws.points, mode="clip")
        np.copyto(dst5[0:3], ws.points.T)
    np.copyto(dst5[3:5], dst5[0:2])


def _gather(ws, table, idx, out):
    """``out (rows, n) = table[idx].T``: whole rows gathered (fast), then one transpose."""
    rows = ws.rows(table.shape[1])
    np.take(table, idx, axis=0, out=rows, mode="clip")
    np.copyto(out, rows.T)


def _cross5(a5, b5, out, tmp):
    """``out = a × b`` for vectors stored as rows x, y, z, x, y."""
    np.multiply(a5[1:4], b5[2:5], out=out)
    np.multiply(a5[2:5], b5[1:4], out=tmp)
    np.subtract(out, tmp, out=out)


def _unit(v, fallback5, ws, dst):
    """``dst = v / |v|`` per column of (3, n) ``v``; zero vectors take ``fallback5[0:3]``."""
    sq, ln = ws.t3, ws.len
    np.multiply(v, v, out=sq)
    np.sum(sq, axis=0, out=ln)
    zero = ln == 0
    np.sqrt(ln, out=ln)
    if zero.any():
        ln[zero] = 1.0
        np.divide(v, ln, out=dst)
        dst[:, zero] = fallback5[0:3, zero]
    else:
        np.divide(v, ln, out=dst)


def _rotated_normals(ws, q, v5, ln, scale_rows, e5, u5, t3, ndst):
    """Unit normals of one chunk into ``ndst``: the rest normals ``ws.n5``, first through the
    cofactor of the blended scale matrix when ``scale_rows`` (its 9 rows) is given, then rotated by
    the unnormalised quaternion (w = ``q[0]``, v = ``v5``, |q|² = ``ln``): |q|² n + 2 (w u + v × u),
    u = v × n, the rotation up to a positive factor (the normalisation takes it out). ``e5``,
    ``u5``, ``t3`` are scratch rows of the workspace."""
    n5, nrm = ws.n5, ws.nrm
    src5 = n5
    if scale_rows is not None:
        _cofactor_times(ws, scale_rows, n5, e5[0:3], ws.t3c)
        np.copyto(e5[3:5], e5[0:2])
        src5 = e5
    _cross5(v5, src5, u5[0:3], t3)
    np.copyto(u5[3:5], u5[0:2])
    np.multiply(u5[0:3], q[0], out=nrm)
    _cross5(v5, u5, t3, ws.t3b)
    np.add(nrm, t3, out=nrm)
    np.multiply(nrm, 2.0, out=nrm)
    np.multiply(src5[0:3], ln, out=t3)
    np.add(nrm, t3, out=nrm)
    _unit(nrm, n5, ws, ndst)


def _cofactor_times(ws, columns, n5, out, tmp):
    """``out (3, n) = cof(A) n = (a1 × a2) nx + (a2 × a0) ny + (a0 × a1) nz``.

    ``columns`` (9, n): A's three columns a0, a1, a2, 3 rows each (column-major); ``n5`` the
    normals as rows x, y, z, x, y. The cofactor matrix is ``det(A) · A⁻ᵀ``: normals transform by
    it like face normals, also where ``det(A) <= 0``. Uses ``ws.c5`` and ``ws.t3`` as scratch.
    """
    c5, t3 = ws.c5, ws.t3
    for c in range(3):
        np.copyto(c5[c, 0:3], columns[3 * c : 3 * c + 3])
        np.copyto(c5[c, 3:5], c5[c, 0:2])
    _cross5(c5[1], c5[2], out, t3)
    np.multiply(out, n5[0], out=out)
    for a, b, comp in ((2, 0, 1), (0, 1, 2)):
        _cross5(c5[a], c5[b], tmp, t3)
        np.multiply(tmp, n5[comp], out=tmp)
        np.add(out, tmp, out=out)


def lbs_chunk(ws, layout, c, table, s, e, k, want_normals, dst, ndst, summed=None):
    """LBS of chunk c (vertices s..e, inputs in ws.p5, ws.n5) into dst and ndst (3, n)."""
    idx, wgt = layout._slot_indices, layout._slot_weights
    acc, gat = ws.acc[:12], ws.gat[:12]
    dense = layout._dense[c]
    if summed is not None:  # the weighted sum, already made (blend: with DQS's rows)
        acc = summed
    elif dense is not None:
        _weighted_sum(table[dense[0]].T, dense[1], acc)
    else:
        _gather(ws, table, idx[0, s:e], acc)
        if not layout._first_is_one[c]:
            np.multiply(acc, wgt[0, s:e], out=acc)
        for j in range(1, k):
            _gather(ws, table, idx[j, s:e], gat)
            np.multiply(gat, wgt[j, s:e], out=gat)
            np.add(acc, gat, out=acc)
    p5, t3, res = ws.p5, ws.t3, ws.res
    # p' = A p: columns 0..2 times x, y, z plus column 3.
    np.multiply(acc[0:3], p5[0], out=res)
    for c in (1, 2):
        np.multiply(acc[3 * c : 3 * c + 3], p5[c], out=t3)
        np.add(res, t3, out=res)
    np.add(res, acc[9:12], out=res)
    np.multiply(res, layout._inv_total[s:e], out=dst)  # the weights are relative
    if want_normals:
        _cofactor_times(ws, acc[0:9], ws.n5, ws.nrm, ws.t3b)  # the blended matrix's 3×3 columns
        _unit(ws.nrm, ws.n5, ws, ndst)


def _dqs_sum(ws, layout, c, table, scaled, flip, s, e, k, summed):
    """(rows, n) sum of chunk c's bone rows of ``table``, weighted by Blender's DQS sign rule.

    ``flip``: do the hemisphere test (else every slot is known to enter positive: ``table`` is
    then the hemisphere-signed one). ``summed``: the sum, already made (only without flips).
    """
    idx, wgt = layout._slot_indices, layout._slot_weights
    rows = table.shape[1]
    flipped = _FLIPPED_ROWS if scaled else rows
    acc, gat = ws.acc[:rows], ws.gat[:rows]
    dot, w = ws.dot, ws.wgt
    dense = None if flip else layout._dense[c]
    if summed is not None:
        acc = summed
    elif dense is not None:  # no flips: the plain weighted sum, one matrix product
        _weighted_sum(table[dense[0]].T, dense[1], acc)
    else:
        # Slot 0 enters with its weight as is (the running sum is zero).
        _gather(ws, table, idx[0, s:e], acc)
        if not layout._first_is_one[c]:
            np.multiply(acc, wgt[0, s:e], out=acc)
    for j in range(1, k if dense is None else 1):
        _gather(ws, table, idx[j, s:e], gat)
        if flip:
            # Flip where dot(q_bone, q_sum) < 0 (−0.0 counts as 0: Blender does not flip).
            np.einsum("ij,ij->j", gat[_Q], acc[_Q], out=dot)
            np.add(dot, 0.0, out=dot)
            np.copysign(wgt[j, s:e], dot, out=w)
            np.multiply(gat[:flipped], w, out=gat[:flipped])
            if scaled:
                np.multiply(gat[flipped:], wgt[j, s:e], out=gat[flipped:])
        else:
            np.multiply(gat, wgt[j, s:e], out=gat)
        np.add(acc, gat, out=acc)
    return acc


def dqs_chunk(ws, layout, c, table, scaled, flip, s, e, k, want_normals, dst, ndst, summed=None):
    """DQS of chunk c (vertices s..e, inputs in ws.p5, ws.n5) into dst and ndst (3, n).

    ``flip``, ``summed``: as for :func:`_dqs_sum`.
    """
    acc = _dqs_sum(ws, layout, c, table, scaled, flip, s, e, k, summed)
    t4, t3, dot = ws.t4, ws.t3, ws.dot
    p5, v5, e5, res = ws.p5, ws.v5, ws.e5, ws.res
    q, d0, dv = acc[_Q], acc[4], acc[5:8]
    if scaled:
        # Scale pivot at the vertex: dual += K (p, 1).
        dual = acc[_D]
        for c in range(3):
            np.multiply(acc[8 + 4 * c : 12 + 4 * c], p5[c], out=t4)
            np.add(dual, t4, out=dual)
        np.add(dual, acc[20:24], out=dual)
    np.copyto(v5[0:3], q[1:4])
    np.copyto(v5[3:5], q[1:3])
    # (M(q) p + t) / |q|² = p + 2 (w e + v × e − d0 v) / |q|², e = v × p + dv.
    _cross5(v5, p5, e5[0:3], t3)
    np.add(e5[0:3], dv, out=e5[0:3])
    np.copyto(e5[3:5], e5[0:2])
    np.multiply(e5[0:3], q[0], out=res)
    _cross5(v5, e5, t3, ws.t3b)
    np.add(res, t3, out=res)
    np.multiply(v5[0:3], d0, out=t3)
    np.subtract(res, t3, out=res)
    ln = ws.len
    np.multiply(q, q, out=t4)
    np.sum(t4, axis=0, out=ln)
    np.divide(2.0, ln, out=dot)
    np.multiply(res, dot, out=res)
    np.add(res, p5[0:3], out=dst)

    if want_normals:
        # cof(S) n with S the unflipped blend of the scale matrices, columns in rows 24..32.
        _rotated_normals(ws, q, v5, ln, acc[_S] if scaled else None, e5, ws.c5[0], t3, ndst)



def blend_chunk(ws, layout, c, frame, both, factor, s, e, k, want_normals, dst, ndst):
    """``lbs + f (dqs − lbs)`` of chunk c for the per-vertex factors ``factor`` (n,) in [0, 1].

    ``both`` (B, 12 + rows): the LBS table beside the signed DQS table, so that one matrix product
    sums the rows of both skins where the chunk has dense weights and no flips. Chunks whose
    factors are all 0 (or whose vertices have one bone) run LBS only, all 1 DQS only.
    """
    flip = frame.flips[c]
    if k == 1 or factor.max() == 0.0:  # one bone per vertex: LBS and DQS agree
        lbs_chunk(ws, layout, c, frame.lbs, s, e, k, want_normals, dst, ndst)
        return
    table = frame.for_chunk(c)
    if factor.min() == 1.0:
        dqs_chunk(ws, layout, c, table, frame.scaled, flip, s, e, k, want_normals, dst, ndst)
        return
    dense = None if flip else layout._dense[c]
    lsum = dsum = None
    if dense is not None:
        summed = ws.both[: both.shape[1]]
        _weighted_sum(both[dense[0]].T, dense[1], summed)
        lsum, dsum = summed[:12], summed[12:]
    dqs_chunk(ws, layout, c, table, frame.scaled, flip, s, e, k, want_normals, ws.dqs, ws.dqs_n, dsum)
    lbs_chunk(ws, layout, c, frame.lbs, s, e, k, want_normals, ws.lbs, ws.lbs_n, lsum)
    np.subtract(ws.dqs, ws.lbs, out=ws.dqs)
    np.multiply(ws.dqs, factor, out=ws.dqs)
    np.add(ws.lbs, ws.dqs, out=dst)
    if want_normals:
        np.subtract(ws.dqs_n, ws.lbs_n, out=ws.dqs_n)
        np.multiply(ws.dqs_n, factor, out=ws.dqs_n)
        np.add(ws.lbs_n, ws.dqs_n, out=ws.nrm)
        _unit(ws.nrm, ws.n5, ws, ndst)


def rotation_chunk(ws, layout, c, frame, s, e, k, dst):
    """Chunk c's blended unit rotation quaternions (w, x, y, z) into ``dst`` (4, n).

    The quaternions are summed exactly as :func:`dqs_chunk` sums them (Blender's order-dependent
    sign test, or the hemisphere-signed table where it cannot flip), then normalised. The sign of
    the result is not canonical (w may be negative): q and −q are the same rotation.
    """
    quat, signed = frame.quat_tables()
    flip = frame.flips[c]
    acc = _dqs_sum(ws, layout, c, quat if flip else signed, False, flip, s, e, k, None)
    ln = ws.len
    np.multiply(acc, acc, out=ws.t4)
    np.sum(ws.t4, axis=0, out=ln)
    np.sqrt(ln, out=ln)
    np.maximum(ln, 1e-30, out=ln)  # never 0: each bone enters in the running sum's hemisphere
    np.divide(acc, ln, out=dst)


# Rows of the per-frame CoR bone table (:func:`cor_tables`): the LBS table's 3x4 deform matrix
# (column-major), with scaled bones the 3x3 scale matrix (column-major), then the quaternion.
_CL = slice(0, 12)
_CS = slice(12, 21)


class CorCenters:
    """What :func:`cor_chunk` reads of one bind's centres of rotation, made once per (layout, centres).

    ``c4`` per chunk (4, n) float32, contiguous: the chunk's centres in the layout's processing
    order as rows x, y, z, 1 (the (p*, 1) that LBS(p*) takes, with no gather or transpose per frame;
    einsum takes a slow path on row-strided operands); ``dense`` per chunk: the
    layout's dense weights times each vertex's ``1 / sum w`` ((bones, W') or None), so that LBS's
    division by the total weight happens inside the chunk's one matrix product (the quaternion's
    scale does not matter: it is normalised). A one-bone vertex has relative weight 1 and total 1,
    so its column of W' is exactly its column of W. :meth:`offsets` keeps ``p - p*`` for the last
    rest positions it was given. Memory: 48 bytes a vertex plus 4 per (vertex, bone of its chunk).

    ``kept`` (class attribute, weak in the layout): layout -> (a copy of the float32 centres, their
    CorCenters), the last centres array :func:`dqskin.core.cor.cor` was given for that layout.
    """

    kept = weakref.WeakKeyDictionary()

    def __init__(self, layout, centers32):
        order = layout._order
        c = centers32 if order is None else centers32[order]
        self.layout = weakref.ref(layout)
        self.c4 = []
        for s, e, _ in layout._chunks:
            c4 = np.ones((4, e - s), np.float32)
            c4[0:3] = c[s:e].T
            self.c4.append(c4)
        inv = layout._inv_total
        self.dense = [
            None if d is None else (d[0], d[1] * inv[s:e]) for d, (s, e, _) in zip(layout._dense, layout._chunks)
        ]
        self._points = None  # the rest positions of _offsets (a copy)
        self._offsets = None

    def offsets(self, points):
        """Per chunk, (5, n) float32 ``p - p*`` as rows x, y, z, x, y (contiguous, in processing
        order), for ``points`` (N, 3) float32: made when the points differ from the last ones
        (compared exactly), else kept. A rest mesh rarely changes between frames; one comparison
        costs less than the gather and transpose of the points and the subtraction it saves."""
        if self._points is None or not np.array_equal(points, self._points):
            layout = self.layout()
            p = points if layout._order is None else points[layout._order]
            offsets = []
            for (s, e, _), c4 in zip(layout._chunks, self.c4):
                d5 = np.empty((5, e - s), np.float32)
                np.subtract(p[s:e].T, c4[0:3], out=d5[0:3])
                d5[3:5] = d5[0:2]
                offsets.append(d5)
            self._points, self._offsets = points.copy(), offsets
        return self._offsets


def cor_tables(frame):
    """(blender, signed, quat) float32 tables of :func:`cor_chunk` for a :class:`DqsFrame`:
    (B, 16 or 25) rows of the LBS matrix, the scale matrix (only when a bone is scaled) and the
    quaternion (w, x, y, z), with Blender's signs (``blender``) or hemisphere-signed for chunks
    without flips (``signed``); ``quat`` (B, 4) Blender's quaternions alone (16-byte rows: numpy's
    fast row gather)."""
    quat, signed = frame.quat_tables()
    extra = [frame.table[:, _S]] if frame.scaled else []
    tables = tuple(np.ascontiguousarray(np.concatenate([frame.lbs] + extra + [q], axis=1)) for q in (quat, signed))
    return tables + (quat,)


def _cor_sum(ws, layout, c, table, quat, flip, s, e, k, dense):
    """(rows, n) weighted sum of chunk c's rows of ``table`` (:func:`cor_tables`), the quaternion
    rows (the last 4) with DQS's sign rule. ``dense``: the chunk's (bones, W') of
    :class:`CorCenters` or None; with it the sum is already divided by the total weight."""
    idx, wgt = layout._slot_indices, layout._slot_weights
    rows = table.shape[1]
    nq = rows - 4
    acc, gat, dot, w = ws.acc[:rows], ws.gat[:rows], ws.dot, ws.wgt
    cq = slice(nq, rows)
    if dense is not None and not flip:  # everything in one product (4 + 12 rows: DQS's 8 + 8)
        _weighted_sum(table[dense[0]].T, dense[1], acc)
        return acc
    if dense is not None:  # the plain rows in one product, the quaternions slot by slot
        _weighted_sum(table[dense[0], :nq].T, dense[1], acc[:nq])
        qa, qg = acc[cq], gat[cq]
        _gather(ws, quat, idx[0, s:e], qa)
        if not layout._first_is_one[c]:
            np.multiply(qa, wgt[0, s:e], out=qa)
        for j in range(1, k):
            _gather(ws, quat, idx[j, s:e], qg)
            np.einsum("ij,ij->j", qg, qa, out=dot)
            np.add(dot, 0.0, out=dot)  # -0.0 counts as 0: no flip
            np.copysign(wgt[j, s:e], dot, out=w)
            np.multiply(qg, w, out=qg)
            np.add(qa, qg, out=qa)
        return acc
    _gather(ws, table, idx[0, s:e], acc)
    if not layout._first_is_one[c]:
        np.multiply(acc, wgt[0, s:e], out=acc)
    for j in range(1, k):
        _gather(ws, table, idx[j, s:e], gat)
        if flip:  # Blender's test on the quaternion rows; the others take the plain weight
            np.einsum("ij,ij->j", gat[cq], acc[cq], out=dot)
            np.add(dot, 0.0, out=dot)
            np.copysign(wgt[j, s:e], dot, out=w)
            np.multiply(gat[cq], w, out=gat[cq])
            np.multiply(gat[:nq], wgt[j, s:e], out=gat[:nq])
        else:
            np.multiply(gat, wgt[j, s:e], out=gat)
        np.add(acc, gat, out=acc)
    return acc


def cor_chunk(ws, layout, c, table, quat, flip, s, e, k, want_normals, dst, ndst, prepared, offsets):
    """Centers of Rotation of chunk c: ``R(q) S (p - p*) + LBS(p*)``, normals ``unit(R(q) cof(S) n)``.

    ``table`` and ``quat`` are of :func:`cor_tables` (``table`` Blender's where ``flip``, else the
    signed one); ``prepared`` the :class:`CorCenters` of the layout and ``offsets`` its
    :meth:`~CorCenters.offsets` (per chunk (5, n)) for this frame's points (which then need not
    be loaded). The LBS and scale rows are plain weighted sums: where the chunk has dense weights, one matrix
    product with W' (with the quaternions too when the chunk cannot flip: 16 rows against DQS's 8);
    the quaternions of a chunk that can flip are summed slot by slot with DQS's sign test (4 rows a
    slot). Normals in ws.n5.
    """
    dense = prepared.dense[c]
    acc = _cor_sum(ws, layout, c, table, quat, flip, s, e, k, dense)
    rows = acc.shape[0]
    scaled = rows > 16
    res, t3, dot = ws.res, ws.t3, ws.dot
    c4 = prepared.c4[c]
    e5 = offsets[c]  # p - p* as rows x, y, z, x, y: exactly 0 for a one-bone vertex (p* = p)
    if scaled:  # S (p - p*), S = the weight-blended scale matrices (divided by the total weight in W')
        sd = ws.e5
        np.multiply(acc[12:15], e5[0], out=sd[0:3])
        for i in (1, 2):
            np.multiply(acc[12 + 3 * i : 15 + 3 * i], e5[i], out=t3)
            np.add(sd[0:3], t3, out=sd[0:3])
        if dense is None:
            np.multiply(sd[0:3], layout._inv_total[s:e], out=sd[0:3])
        np.copyto(sd[3:5], sd[0:2])
        e5 = sd
    # LBS(p*) = ((A_x x + A_y y) + A_z z) + t, summed in lbs_chunk's order, so a one-bone vertex
    # (p* = p, e = 0) gets its LBS bits; then + e
    np.einsum("crn,cn->rn", acc[0:12].reshape(4, 3, e - s), c4, out=res)
    if dense is None:  # the plain sums still carry the total weight
        np.multiply(res, layout._inv_total[s:e], out=res)
    np.add(res, e5[0:3], out=res)
    q = acc[rows - 4 : rows]
    # v as rows x, y, z, x, y in place: the two rows after the quaternion's take x, y
    full = ws.acc[: rows + 2]
    np.copyto(full[rows : rows + 2], q[1:3])
    v5 = full[rows - 3 : rows + 2]
    ln = ws.len
    # |q|^2 > 0: every bone enters in the running sum's hemisphere (or all pairs agree), and the
    # heaviest weight of a vertex is at least 1/k of its total
    np.einsum("ij,ij->j", q, q, out=ln)
    # R(q) e = e + 2 (w u + v x u) / |q|^2, u = v x e
    u5 = ws.c5[0]
    _cross5(v5, e5, u5[0:3], t3)
    np.copyto(u5[3:5], u5[0:2])
    rot = ws.nrm
    np.multiply(u5[0:3], q[0], out=rot)
    _cross5(v5, u5, t3, ws.t3b)
    np.add(rot, t3, out=rot)
    np.divide(2.0, ln, out=dot)
    np.multiply(rot, dot, out=rot)
    np.add(res, rot, out=dst)

    if want_normals:
        _rotated_normals(ws, q, v5, ln, acc[_CS] if scaled else None, ws.e5, u5, t3, ndst)


def load_points(ws, layout, points, s, e):
    """Chunk s..e of ``points`` (N, 3) into ``ws.p5`` (for a body whose runner did not load them)."""
    _load(ws, points, ws.p5, layout._order, s, e)


def _targets(ws, out, normals_out, order, s, e):
    """Where a chunk's last operation writes: transposed (3, n) views of the output rows, or,
    in sorted order, buffers that :func:`_scatter` then puts in place."""
    if order is None:
        return out[s:e].T, (normals_out[s:e].T if normals_out is not None else None)
    return ws.store[: out.shape[1]], (ws.store_n if normals_out is not None else None)


def _scatter(ws, out, normals_out, order, s, e):
    if order is not None:
        out[order[s:e]] = ws.store[: out.shape[1]].T
        if normals_out is not None:
            normals_out[order[s:e]] = ws.store_n.T


def chunk_runner(layout, points, normals, out, normals_out, body):
    """The per-chunk kernel ``kernel(ws, c, s, e, k)``: load the inputs into ``ws.p5`` (points,
    unless None) and ``ws.n5`` (normals, unless None), ``body(ws, c, s, e, k, dst, ndst)``, store.

    ``out`` (N, w) and ``normals_out`` (N, 3) or None are the outputs; ``dst`` (w, n) and ``ndst``
    (3, n) are where the body's last operation writes (views of them, or buffers scattered after).
    """
    order = layout._order
    want = normals is not None

    def kernel(ws, c, s, e, k):
        if points is not None:
            _load(ws, points, ws.p5, order, s, e)
        if want:
            _load(ws, normals, ws.n5, order, s, e)
        dst, ndst = _targets(ws, out, normals_out, order, s, e)
        body(ws, c, s, e, k, dst, ndst)
        _scatter(ws, out, normals_out, order, s, e)

    return kernel
