"""Linear blend and dual-quaternion skinning, computed as Blender's Armature modifier computes them.

Numpy only. The three kernels reproduce ``armature_deform.cc`` and ``math_rotation`` of
Blender (Preserve Volume off = :func:`lbs`, on = :func:`dqs`) and add a per-vertex blend of the
two (:func:`blend`). Shapes::

    indices  (N, k) int     bone of each influence slot, in the vertex's own group order
    weights  (N, k) float   0 in unused slots; k is the mesh's own largest influence count
    points   (N, 3) float32 rest positions (the modifier's input), one space with the matrices
    normals  (N, 3) float32 optional rest normals
    deform   (B, 4, 4)      per bone, rest point -> posed point: ``deform[b] @ (x, y, z, 1)``;
                            in Blender ``pose_bone.matrix @ bone.matrix_local.inverted()``
    rest     (B, 4, 4)      per bone, ``bone.matrix_local`` (Blender's ``basemat``), used by the
                            scale branch of DQS

What Blender does, and so what these kernels do
-----------------------------------------------
LBS: ``p' = p + Σ wᵢ (Mᵢ p − p) / Σ wᵢ``. Weights act as normalised: they need not sum to 1.

DQS, per bone (``mat4_to_dquat(basemat=rest, mat=deform)``), see :func:`bone_motors`:

- ``baseRS = deform · rest``. When ``deform``'s 3×3 part is not orthonormal (tolerance 1e-5
  on the column dot products), or ``det(deform) < 0``, or the squared distance of baseRS's
  column lengths from (1, 1, 1) exceeds 1e-8, the bone takes the *scale branch*: baseRS is
  orthogonalised keeping its Y axis (the bone's axis), ``R = baseR · rest⁻¹`` is the rigid part
  and ``scale = rest · (baseR⁻¹ · baseRS) · rest⁻¹`` the scale/shear matrix. Otherwise
  ``R = deform`` and the bone has no scale.
- the rotation quaternion of R has w ≥ 0 (Blender's canonical ``mat3_normalized_to_quat``,
  zero-scale matrices giving the identity); the dual part is ``½ (0, t) ⊗ q``.

DQS, per vertex (``add_weighted_dq_dq_pivot``, ``normalize_dq``, ``mul_v3m3_dq``):

- the influences are added in the vertex's own slot order; a bone whose quaternion has a
  negative dot product with the running sum enters with a negated weight, so the first bone
  always enters positive and the result depends on the order;
- a bone with scale first moves its scale pivot to the vertex (Blender PR #108134): its dual
  part gains ``½ q ⊗ (0, scale·p − p)``, after which the scale matrix itself drops out of the
  position; the (3×3) scale matrices blended with the *unflipped* weights only enter the
  normals;
- the sum is applied as ``(M(q) p + t) / |q|²``, which normalises it (the division by Σ w
  cancels).

Both: a vertex whose total weight is ≤ 1e-4 stays where it is (normal unchanged).
Zero-scale bones (used to hide geometry) collapse their vertices and give no NaN.

Normals
-------
Blender's modifier outputs positions only and recomputes normals from the faces; these kernels
return per-vertex normals that transform like those face normals: LBS by the blended matrix's
inverse transpose, DQS by the blended rotation (for bones with scale: the rotation times the
inverse transpose of the unflipped blended scale matrix). The inverse transpose is applied as
the cofactor matrix (``det · A⁻ᵀ``): the same direction for ``det > 0`` and, for mirroring
deformations, the direction the face winding gives. Results are unit vectors; where the
transformed normal vanishes (geometry collapsed by a zero-scale bone) the rest normal is kept.

Blend
-----
:func:`blend` takes a per-vertex ``factor`` in [0, 1] (Maya's "weight blended" skinning):
positions ``(1 − f) · p_lbs + f · p_dqs`` and normals ``unit((1 − f) · n_lbs + f · n_dqs)``.
The two skins are blended after each is complete; nothing inside either is mixed.

180° and the DQS discontinuity
------------------------------
When two bones of one vertex are rotated by 180° relative to each other, their quaternions
are orthogonal (dot product 0) and the hemisphere test flips sides as the rotation crosses
180°: the blended rotation jumps (for a 0.5/0.5 joint from +90° to −90° of twist). Blender has
exactly this discontinuity and so do we, on purpose: we follow Blender's test (flip only when
the dot product is < 0), so the jump happens at the same pose. Only within float rounding of
exactly 180° may the side chosen differ from Blender's. LBS has no jump but collapses there
(the candy-wrapper: radius 0 at 180°).

Performance layout
------------------
Once per bind, :class:`SkinLayout` stores slot-major ``(k, N)`` bone indices and weights
(zero slots compacted away, order kept), the weights relative to each vertex's first one (so
slot 0 needs no multiplication: both kernels ignore a per-vertex weight scale), the slots each
chunk of vertices uses (vertices are processed by decreasing influence count when counts
vary), the bone pairs that share a vertex in each chunk, the unweighted vertices, and, for each
chunk whose vertices use few bones (at most max(16, 3k), and 32), its weights as a dense
bone-by-vertex float32 matrix.

Per frame: one small float32 bone table ``(B, rows)`` (8 rows for DQS, 33 with scaled bones,
12 for LBS); then, per chunk of 8192 vertices (its working set stays in L2), each slot gathers
whole table rows, transposes them once to structure-of-arrays and accumulates in preallocated
float32 buffers; the last operation writes straight into the (N, 3) output. Where a chunk
has a dense weight matrix and cannot flip (LBS always; DQS in the chunks below), the weighted
sum of its bones' rows is one matrix product ``table[bones].T @ W`` instead of k gathers
(100k vertices, 4 influences, 16 bones: DQS kernel 4.7 -> 2.1 ms, LBS 4.9 -> 1.0 ms). DQS's hemisphere
test runs only in chunks where two bones sharing a vertex stay 90° or more apart as
quaternions (180° as rotations) even after each bone's quaternion is given the sign that
puts it in its neighbours' hemisphere (``SkinLayout._hemispheres``); elsewhere the test would
flip exactly the bones signed opposite to the first, so those chunks blend the signed
quaternions with no test (a twist chain past 180° thus keeps the fast path). Chunks whose vertices all have
one influence take the bone's matrix, which is what DQS gives for a single bone. Chunks are spread over a pool of
threads (numpy releases the GIL in its loops). There is no Python loop over vertices: the loops
are over chunks and over the k influence slots. A layout owns its buffers: do not use one
layout from two threads at once.
"""

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = [
    "WEIGHT_EPSILON",
    "SkinLayout",
    "BoneMotors",
    "bone_motors",
    "lbs",
    "dqs",
    "blend",
    "limit_influences",
]

#: A vertex whose total weight is at most this stays at rest (Blender: ``contrib > 0.0001f``).
WEIGHT_EPSILON = 1e-4

# Blender's tolerances in mat4_to_dquat / is_orthonormal_m3 / normalize_v3.
_ORTHONORMAL_TOL = 1e-5
_SCALE_TOL2 = 1e-8
_NORMALIZE_MIN2 = 1e-35

# Vertices per chunk: the per-chunk working set (a few (8, n) float32 arrays) stays in L2.
_CHUNK = 8192
# A chunk whose vertices use at most this many bones (and at most max(16, 3k)) keeps a dense
# bone-by-vertex weight matrix: its weighted sums become one matrix product.
_DENSE_MAX_BONES = 32
# Worker threads for the per-frame kernels.
_THREADS = max(1, min(4, os.cpu_count() or 1))

# Rows of the per-frame DQS bone table.
_Q = slice(0, 4)  # rotation quaternion (w, x, y, z)
_D = slice(4, 8)  # dual part (Blender's DualQuat.trans)
_K = slice(8, 24)  # pivot map: dual += K (p, 1); 4 blocks of 4 rows, one per (x, y, z, 1)
_S = slice(24, 33)  # 3x3 scale matrix, column-major (normals only)
_FLIPPED_ROWS = 24  # rows 0..23 take the sign-flipped weight, the scale rows the plain one


# ------------------------------------------------------------------------------------------------
# Input checks
# ------------------------------------------------------------------------------------------------


def _matrices(m, name, count=None):
    """(B, 4, 4) float64 copy of ``m``, finite, else ValueError."""
    try:
        m = np.array(m, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a (B, 4, 4) array of numbers: {exc}") from None
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (B, 4, 4), got {m.shape}")
    if count is not None and m.shape[0] != count:
        raise ValueError(f"{name} has {m.shape[0]} matrices but the skin layout has {count} bones")
    bad = ~np.isfinite(m).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"{name}: the matrices of bones {_some(np.flatnonzero(bad))} contain NaN or Inf")
    return m


def _some(items, limit=8):
    items = [int(i) for i in items]
    text = ", ".join(str(i) for i in items[:limit])
    return text + (f", … ({len(items)} in all)" if len(items) > limit else "")


def _vectors(v, name, n):
    """(n, 3) float32 C-contiguous view or copy of ``v``, else ValueError (no finiteness scan)."""
    v = np.asarray(v)
    if v.ndim != 2 or v.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {v.shape}")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise ValueError(f"{name} must be numeric, got dtype {v.dtype}")
    return np.ascontiguousarray(v, dtype=np.float32)


def _output(out, name, n):
    if out is None:
        return np.empty((n, 3), dtype=np.float32)
    if not isinstance(out, np.ndarray) or out.shape != (n, 3) or out.dtype != np.float32:
        raise ValueError(f"{name} must be a float32 array of shape ({n}, 3)")
    if not out.flags.c_contiguous:
        raise ValueError(f"{name} must be C-contiguous")
    return out


# ------------------------------------------------------------------------------------------------
# The bind: weights and their gather layout
# ------------------------------------------------------------------------------------------------


class _Workspace:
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
        self.store = np.empty((3, n), f)  # sorted order: results before their scatter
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


class SkinLayout:
    """Weights of a mesh, validated, with their per-frame gather layout precomputed.

    Build it with :meth:`from_weights`. Attributes:

    - ``indices`` (N, k) int32 and ``weights`` (N, k) float32: the validated input, as given
      (slot order kept: it decides DQS's sign flips);
    - ``vertex_count`` N, ``influence_count`` k, ``bone_count`` B;
    - ``total_weight`` (N,) float32 and ``rest_vertices`` (indices of the vertices whose total
      weight is ≤ 1e-4, which stay at rest).

    A layout owns preallocated work buffers, so one layout must not be used by two calls at
    the same time (a call may itself run on several threads). The kernels may write in place
    (``out=points``, ``normals_out=normals``).
    """

    def __init__(self, indices, weights, bone_count, chunk=_CHUNK, threads=_THREADS, sort=None):
        # Use from_weights: this constructor trusts its (validated) input. ``sort`` forces
        # (True) or forbids (False) processing vertices by influence count; None decides.
        self.indices = indices
        self.weights = weights
        self.bone_count = int(bone_count)
        self.vertex_count, self.influence_count = indices.shape
        n = self.vertex_count
        self.total_weight = weights.sum(axis=1, dtype=np.float64).astype(np.float32)
        active = self.total_weight > WEIGHT_EPSILON
        self.rest_vertices = np.flatnonzero(~active)

        # Compact the non-zero weights to the front, keeping their order (Blender skips zero
        # weights, so this changes nothing), then store slot-major for contiguous gathers.
        nonzero = weights > 0
        order = np.argsort(~nonzero, axis=1, kind="stable")
        k = max(1, self.influence_count)
        slots_idx = np.zeros((k, n), dtype=np.intp)
        rel = np.zeros((k, n))
        if self.influence_count:
            used = np.take_along_axis(nonzero, order, axis=1)
            slots_idx[:] = np.where(used, np.take_along_axis(indices, order, axis=1), 0).T
            rel[:] = np.take_along_axis(weights, order, axis=1).T
        counts = nonzero.sum(axis=1)
        # Relative weights, divided by the first one, so slot 0 needs no multiplication. Both
        # kernels ignore a per-vertex scale of the weights (DQS divides by |q|², LBS divides
        # by the total at the end, normals are unit). A first weight below 1e-6 of the total
        # would give huge ratios: those vertices divide by their total instead.
        total = rel.sum(axis=0)
        by_first = (rel[0] > 0) & (rel[0] >= 1e-6 * total)
        rel /= np.where(by_first, rel[0], np.where(total > 0, total, 1.0))
        # Unweighted vertices: one full-weight slot on bone 0 keeps the arithmetic finite; their
        # results are replaced by the rest values afterwards.
        slots_idx[:, ~active] = 0
        rel[:, ~active] = 0.0
        rel[0, ~active] = 1.0
        counts = np.where(active, counts, 1)
        inv_total = 1.0 / rel.sum(axis=0)

        # Processing order: by decreasing influence count when counts vary enough, so that a
        # chunk runs only the slots its vertices use.
        kmax = int(counts.max()) if n else 1
        if sort is None:
            sort = n > 0 and counts.sum() < 0.8 * n * kmax
        self._order = np.argsort(-counts, kind="stable") if sort else None
        if self._order is not None:
            slots_idx, rel = slots_idx[:, self._order], rel[:, self._order]
            counts, inv_total = counts[self._order], inv_total[self._order]
        self._slot_indices = np.ascontiguousarray(slots_idx)
        self._slot_weights = np.ascontiguousarray(rel, dtype=np.float32)
        self._inv_total = inv_total.astype(np.float32)

        self._chunk = int(chunk)
        starts = np.arange(0, n, self._chunk)
        self._chunks = [
            (int(s), int(min(s + self._chunk, n)), int(counts[s : s + self._chunk].max()))
            for s in starts
        ]
        # Chunks whose slot-0 weights are all exactly 1 skip that multiplication.
        self._first_is_one = [bool((self._slot_weights[0, s:e] == 1.0).all()) for s, e, _ in self._chunks]
        self._dense = [self._dense_weights(s, e, k) for s, e, k in self._chunks]
        self._threads = max(1, int(threads))
        self._thread_stats = {}
        self._workspaces = {}
        self._lock = threading.Lock()
        self._shared_bone_pairs(counts)

    @classmethod
    def from_weights(cls, indices, weights, bone_count):
        """Validate dense weights and precompute their gather layout.

        Parameters
        ----------
        indices : (N, k) int
            Bone index of each influence slot, in the vertex's own group order (the order
            Blender adds them in, which decides DQS's sign flips).
        weights : (N, k) float
            Weight of each slot, ≥ 0; 0 marks an unused slot (its index is then ignored and
            may be anything, e.g. -1). Weights need not sum to 1: they are normalised.
        bone_count : int
            B, the number of bones the deform matrices will have.

        Raises
        ------
        ValueError
            Wrong shapes or types, NaN or Inf weights, negative weights, or a weighted slot
            whose bone index is outside ``[0, bone_count)``.
        """
        if isinstance(bone_count, bool) or not isinstance(bone_count, (int, np.integer)):
            raise ValueError(f"bone_count must be an integer, got {bone_count!r}")
        if bone_count < 1:
            raise ValueError(f"bone_count must be at least 1, got {bone_count}")
        indices = np.asarray(indices)
        weights = np.asarray(weights)
        if indices.ndim != 2 or weights.ndim != 2 or indices.shape != weights.shape:
            raise ValueError(
                "indices and weights must both have shape (N, k); "
                f"got {indices.shape} and {weights.shape}"
            )
        if not np.issubdtype(indices.dtype, np.integer):
            raise ValueError(f"indices must be integers, got dtype {indices.dtype}")
        if not (np.issubdtype(weights.dtype, np.floating) or np.issubdtype(weights.dtype, np.integer)):
            raise ValueError(f"weights must be numbers, got dtype {weights.dtype}")
        weights = np.array(weights, dtype=np.float32)
        bad = ~np.isfinite(weights)
        if bad.any():
            rows = np.flatnonzero(bad.any(axis=1))
            raise ValueError(f"weights contain NaN or Inf at vertices {_some(rows)}")
        if (weights < 0).any():
            rows = np.flatnonzero((weights < 0).any(axis=1))
            raise ValueError(f"weights must not be negative; vertices {_some(rows)} have negative weights")
        used = weights > 0
        out_of_range = used & ((indices < 0) | (indices >= bone_count))
        if out_of_range.any():
            rows = np.flatnonzero(out_of_range.any(axis=1))
            values = np.unique(indices[out_of_range])
            raise ValueError(
                f"bone indices {_some(values)} at vertices {_some(rows)} are outside "
                f"[0, {bone_count}) for {bone_count} bones"
            )
        indices = np.where(used, indices, 0).astype(np.int32)
        return cls(indices, weights, bone_count)

    def __repr__(self):
        return (
            f"SkinLayout(vertices={self.vertex_count}, influences={self.influence_count}, "
            f"bones={self.bone_count})"
        )

    # -- chunked execution ----------------------------------------------------------------------
    def _workspace(self, key, n):
        with self._lock:
            ws = self._workspaces.get(key)
            if ws is None:
                ws = self._workspaces[key] = _Workspace(n)
        return ws

    def _run(self, kernel, kind):
        """Call ``kernel(ws, chunk, start, stop, slots)`` on every chunk, spread over threads.

        Threads help only when cores are free: on a busy machine handing the GIL between
        threads costs more than it gains. So each layout keeps, per kernel ``kind``, a
        :class:`_ThreadChooser` that times 1 thread against the full thread count.
        """
        chunks = self._chunks
        threads = min(self._threads, len(chunks))
        if threads > 1:
            chooser = self._thread_stats.get(kind)
            if chooser is None or chooser.threads != threads:
                chooser = self._thread_stats[kind] = _ThreadChooser(threads)
            choice = chooser.choose()
            t0 = time.perf_counter()
            self._run_with(kernel, chunks, choice)
            chooser.record(choice, time.perf_counter() - t0)
            return
        self._run_with(kernel, chunks, threads)

    def _run_with(self, kernel, chunks, threads):

        def work(worker):
            for c in range(worker, len(chunks), threads):
                s, e, k = chunks[c]
                key = worker if e - s == self._chunk else ("tail", e - s)
                kernel(self._workspace(key, e - s), c, s, e, k)

        if threads <= 1:
            if chunks:
                work(0)
            return
        for future in _submit(work, threads):
            future.result()

    def _dense_weights(self, s, e, k):
        """(bones (u,) intp, W (u, n) float32) of chunk s..e, or None when it uses too many bones.

        W holds the chunk's relative weights as a dense bone-by-vertex matrix over the u bones
        it uses, so that, where no sign flip can happen, the weighted sum of the bones' table
        rows is one small matrix product ``table[bones].T @ W`` instead of k gathers. A bone a
        vertex names in two slots gets the sum of both weights, which is what the gathers add.
        """
        idx, rel = self._slot_indices[:k, s:e], self._slot_weights[:k, s:e]
        used = rel > 0
        bones = np.unique(idx[used])
        if len(bones) > min(_DENSE_MAX_BONES, max(16, 3 * k)):
            return None
        local = np.searchsorted(bones, idx)
        w = np.zeros((len(bones), e - s), dtype=np.float32)
        cols = np.arange(e - s)
        for j in range(k):  # one slot at a time: its columns are distinct
            m = used[j]
            w[local[j, m], cols[m]] += rel[j, m]
        return bones, w

    def _shared_bone_pairs(self, counts):
        """Per chunk, the bone pairs (min·B + max) that share a vertex, flat with offsets."""
        b = self.bone_count
        idx = self._slot_indices
        found = []
        for s, e, k in self._chunks:
            parts = []
            for i in range(k):
                for j in range(i + 1, k):
                    both = counts[s:e] > j
                    bi, bj = idx[i, s:e][both], idx[j, s:e][both]
                    parts.append(np.minimum(bi, bj) * b + np.maximum(bi, bj))
            flat = np.concatenate(parts) if parts else np.empty(0, np.intp)
            if b <= 512:
                found.append(np.flatnonzero(np.bincount(flat, minlength=b * b)))
            else:
                found.append(np.unique(flat))
        lengths = np.array([len(f) for f in found], dtype=np.intp)
        self._pairs = np.concatenate(found) if found else np.empty(0, np.intp)
        self._pair_offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.intp)
        self._pair_lengths = lengths
        # A spanning forest of the bones that share vertices, in breadth-first order:
        # (bone, its tree parent) pairs, along which the hemisphere signs are propagated.
        codes = np.unique(self._pairs)
        first, second = codes // b, codes % b
        neighbours = [[] for _ in range(b)]
        for u, v in zip(first.tolist(), second.tolist()):
            if u != v:
                neighbours[u].append(v)
                neighbours[v].append(u)
        seen = [False] * b
        tree = []
        for root in range(b):
            if seen[root]:
                continue
            seen[root] = True
            queue = [root]
            for u in queue:
                for v in neighbours[u]:
                    if not seen[v]:
                        seen[v] = True
                        tree.append((v, u))
                        queue.append(v)
        self._sign_tree = tree

    def _hemispheres(self, quat):
        """(B,) ±1 per bone: signs that put the quaternions of bones sharing vertices in one
        hemisphere where that is possible (one sign per tree edge of ``_sign_tree``).

        Blender's running-sum test flips a bone exactly when its sign here differs from the
        first bone's, in every chunk where all pairs sharing a vertex have a positive product
        of signed quaternions (induction over the slots: the running sum is then the first
        bone's sign times a positive blend of the signed quaternions). A dual quaternion and
        its negative move points alike, so such chunks blend the signed quaternions without
        any test: :func:`_flip_chunks` checks exactly that condition.
        """
        sign = np.ones(len(quat))
        if self._sign_tree:
            dots = quat @ quat.T
            for bone, parent in self._sign_tree:
                sign[bone] = sign[parent] if dots[bone, parent] >= 0 else -sign[parent]
        return sign

    def _flip_chunks(self, quat):
        """(chunks,) bool: chunks where two bones of one vertex may have opposite hemispheres,
        even with the signs of :meth:`_hemispheres`.

        Elsewhere every pairwise product of signed quaternions is positive, so Blender's
        running sum flips exactly the bones signed −1 (relative to the first) and DQS needs no
        sign test: it blends the signed quaternions (a pure speed-up: the result is the same).
        """
        flags = np.zeros(len(self._chunks), dtype=bool)
        nonempty = self._pair_lengths > 0
        if nonempty.any():
            sign = self._hemispheres(quat)
            signed = quat * sign[:, None]
            near_or_opposite = ((signed @ signed.T) < 1e-6).ravel()
            flags[nonempty] = np.logical_or.reduceat(near_or_opposite[self._pairs], self._pair_offsets[nonempty])
        return flags



class _ThreadChooser:
    """Picks 1 thread or ``threads`` per call from their measured call times.

    Keeps, per option, ``[calls, average seconds]`` (a moving average, weight 0.3 for the
    newest call; each option's first call only warms up). It runs the faster option and, every
    ``retry`` calls, the other one once. That retry's time replaces the other option's average
    outright instead of entering it with weight 0.3: the old average is at least ``retry`` calls
    old, so it says little about the machine now (the other core turned busy or idle), and one
    retry is enough to switch back. ``self[option]`` gives the record (the benchmark reads it).
    """

    def __init__(self, threads, retry=16):
        self.threads = threads
        self.retry = retry
        self.calls = 0
        self.records = {1: [0, 0.0], threads: [0, 0.0]}
        self._retrying = False

    def __getitem__(self, option):
        return self.records[option]

    def items(self):
        return self.records.items()

    def choose(self):
        one, many = self.records[1], self.records[self.threads]
        call, self.calls = self.calls, self.calls + 1
        self._retrying = False
        if one[0] < 2 or many[0] < 2:  # try each option until it has a timed call
            return self.threads if many[0] <= one[0] else 1
        faster = 1 if one[1] <= many[1] else self.threads
        if call % self.retry == 0:
            self._retrying = True
            return self.threads if faster == 1 else 1
        return faster

    def record(self, option, elapsed):
        rec = self.records[option]
        if rec[0] == 1 or self._retrying:
            rec[1] = elapsed
        elif rec[0] > 1:
            rec[1] = 0.7 * rec[1] + 0.3 * elapsed
        rec[0] += 1


_POOL = None
_POOL_LOCK = threading.Lock()


def _submit(work, threads):
    """Futures of ``work(t)`` for t in range(threads), on the shared pool (grown if needed)."""
    global _POOL
    with _POOL_LOCK:  # submit under the lock: the pool is never replaced mid-submission
        if _POOL is None or _POOL._max_workers < threads:
            if _POOL is not None:
                _POOL.shutdown(wait=False)  # its idle workers exit; submitted work finishes
            _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="dqskin")
        return [_POOL.submit(work, t) for t in range(threads)]


# ------------------------------------------------------------------------------------------------
# Bones: Blender's mat4_to_dquat, vectorised over bones
# ------------------------------------------------------------------------------------------------


def _normalize_rows(v):
    """Blender's normalize_v3 on (..., 3): vectors with |v|² ≤ 1e-35 become zero."""
    n2 = np.einsum("...i,...i->...", v, v)
    ok = n2 > _NORMALIZE_MIN2
    inv = np.where(ok, 1.0 / np.sqrt(np.where(ok, n2, 1.0)), 0.0)
    return v * inv[..., None]


def _orthogonalize_keep_y(m):
    """Blender's ``orthogonalize_m4(m, 1)`` on the 3×3 parts ``m`` (B, 3, 3), columns = axes.

    Keeps the direction of the Y column, rebuilds X and Z orthonormal to it and gives each
    column back its original length.
    """
    size = np.linalg.norm(m, axis=1)
    x, y, z = m[:, :, 0], m[:, :, 1], m[:, :, 2]
    y = _normalize_rows(y)
    first = np.einsum("bi,bi->b", y, x) < 1
    second = ~first & (np.einsum("bi,bi->b", x, z) < 1)
    # Generic case: Z from X × Y, then X from Y × Z.
    z1 = _normalize_rows(_cross(x, y))
    x1 = _cross(y, z1)
    # X (nearly) along Y: X from Y × Z, then Z from X × Y.
    x2 = _normalize_rows(_cross(y, z))
    z2 = _cross(x2, y)
    # Both degenerate: a vector made by permuting Y's components.
    x3 = _normalize_rows(_cross(y, y[:, [1, 2, 0]]))
    z3 = _cross(x3, y)
    xo = np.where(first[:, None], x1, np.where(second[:, None], x2, x3))
    zo = np.where(first[:, None], z1, np.where(second[:, None], z2, z3))
    return np.stack([xo, y, zo], axis=2) * size[:, None, :]


def _quat_from_matrix(m):
    """Blender's ``mat4_to_quat`` on 3×3 parts ``m`` (B, 3, 3): unit (w, x, y, z) with w ≥ 0.

    Columns are normalised first; a negative determinant negates the matrix, a non-finite one
    gives the identity; then ``mat3_normalized_to_quat_fast`` (Mike Day's method): the branch
    (w, x, y or z largest) is chosen by Blender's tests on the diagonal, so degenerate
    (zero-scale) matrices map to the same quaternion as in Blender (the identity for zero).
    """
    n2 = np.einsum("bij,bij->bj", m, m)
    inv = np.zeros_like(n2)
    ok = n2 > _NORMALIZE_MIN2
    inv[ok] = 1.0 / np.sqrt(n2[ok])
    m = m * inv[:, None, :]
    det = np.linalg.det(m)
    if not np.isfinite(det).all():
        m[~np.isfinite(det)] = np.eye(3)
    if (det < 0).any():
        m[det < 0] *= -1.0
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    a, b, c = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    d, e, f = m[:, 1, 0] + m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 2, 1] + m[:, 1, 2]
    # Row i: s_i · q in the branch where component i is the largest (s_i = 2 √trace_i); the
    # matrix is symmetric, its diagonal holds the four traces.
    numerators = np.empty((len(m), 4, 4))
    numerators[:, 0, 0] = 1 + m00 + m11 + m22
    numerators[:, 1, 1] = 1 + m00 - m11 - m22
    numerators[:, 2, 2] = 1 - m00 + m11 - m22
    numerators[:, 3, 3] = 1 - m00 - m11 + m22
    for (i, j), value in zip(((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)), (a, b, c, d, e, f)):
        numerators[:, i, j] = numerators[:, j, i] = value
    branch = np.where(m22 < 0, np.where(m00 > m11, 1, 2), np.where(m00 < -m11, 3, 0))
    rows = np.arange(len(m))
    num = numerators[rows, branch]
    trace = num[rows, branch]
    s = 2.0 * np.sqrt(np.maximum(trace, 0.0))
    s = np.where(num[:, 0] < 0, -s, s)  # Blender's sign choice: w ≥ 0
    q = num / np.where(s != 0, s, 1.0)[:, None]
    q[s == 0] = 0.0
    unit_trace = trace == 1.0
    if unit_trace.any():  # degenerate: only the branch's own component is non-zero
        others_zero = np.count_nonzero(q, axis=1) - (q[rows, branch] != 0) == 0
        fix = unit_trace & others_zero
        q[rows[fix], branch[fix]] = 1.0
    n2 = np.einsum("bi,bi->b", q, q)
    renorm = np.abs(n2 - 1.0) >= 0.0006
    if renorm.any():
        q[renorm] /= np.sqrt(n2[renorm])[:, None]
    return q


def _cross(u, v):
    """Cross products of (B, 3) arrays (np.cross is slow on small arrays)."""
    out = np.empty(np.broadcast(u, v).shape)
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return out


def _quat_to_matrix(q):
    """Rotation matrices (B, 3, 3) of unit quaternions (B, 4) (w, x, y, z)."""
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


class BoneMotors:
    """Per-bone dual quaternions as Blender's ``mat4_to_dquat`` makes them (float64, B bones).

    - ``quat`` (B, 4): rotation quaternion (w, x, y, z), w ≥ 0, of the rigid part R;
    - ``dual`` (B, 4): Blender's dual part ``½ (0, t) ⊗ q``;
    - ``translation`` (B, 3): t, the translation of R;
    - ``rigid`` (B, 4, 4): R;
    - ``scaled`` (B,) bool: the bone took the scale branch;
    - ``scale`` (B, 4, 4): its scale matrix ``rest · S · rest⁻¹`` (identity when not scaled);
    - ``motors`` (B, 8): the rigid parts as unit motors of :mod:`dqskin.core.motor`
      (layout (s, a1, a2, a3, b1, b2, b3, p), q = (s, −a)).
    """

    def __init__(self, quat, dual, rigid, scaled, scale):
        self.quat = quat
        self.dual = dual
        self.rigid = rigid
        self.translation = rigid[:, :3, 3].copy()
        self.scaled = scaled
        self.scale = scale
        self._motors = None

    def __len__(self):
        return len(self.quat)

    @property
    def motors(self):
        if self._motors is None:
            from . import motor

            self._motors = motor.from_quat_translation(self.quat, self.translation)
        return self._motors

    def __repr__(self):
        return f"BoneMotors(bones={len(self)}, scaled={int(self.scaled.sum())})"


def bone_motors(deform, rest):
    """Blender's ``mat4_to_dquat(basemat=rest, mat=deform)`` for every bone.

    Parameters
    ----------
    deform : (B, 4, 4) float
        Deform matrices (rest point -> posed point), ``pose_bone.matrix @ bone.matrix_local⁻¹``.
    rest : (B, 4, 4) float
        ``bone.matrix_local`` of each bone, in the same space.

    Returns
    -------
    BoneMotors
        Quaternions, dual parts, motors, and the scale matrices of bones with scale or shear.

    Raises
    ------
    ValueError
        Wrong shapes, NaN or Inf, or a singular rest matrix.
    """
    mat = _matrices(deform, "deform")
    base = _matrices(rest, "rest", len(mat))
    singular = np.abs(np.linalg.det(base[:, :3, :3])) < 1e-12
    if singular.any():
        raise ValueError(f"rest: the matrices of bones {_some(np.flatnonzero(singular))} are singular")
    b = len(mat)
    eye = np.eye(3)
    base_rs = mat @ base
    size = np.linalg.norm(base_rs[:, :3, :3], axis=1)
    m3 = mat[:, :3, :3]
    gram = np.einsum("bji,bjk->bik", m3, m3)
    orthonormal = np.all(np.abs(gram - eye) <= _ORTHONORMAL_TOL, axis=(1, 2))
    scaled = ~orthonormal | (np.linalg.det(mat) < 0) | (np.sum((size - 1.0) ** 2, axis=1) > _SCALE_TOL2)

    rigid = mat.copy()
    scale = np.zeros((b, 4, 4))
    scale[:, [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    if scaled.any():
        rs = base_rs[scaled]
        base_quat = _quat_from_matrix(_orthogonalize_keep_y(rs[:, :3, :3]))
        base_r = np.zeros_like(rs)
        base_r[:, :3, :3] = _quat_to_matrix(base_quat)
        base_r[:, :, 3] = rs[:, :, 3]
        base_inv = np.linalg.inv(base[scaled])
        rigid[scaled] = base_r @ base_inv
        s = np.linalg.inv(base_r) @ rs
        scale[scaled] = base[scaled] @ s @ base_inv
    quat = _quat_from_matrix(rigid[:, :3, :3])
    # Dual part ½ (0, t) ⊗ q = ½ (−t·v, w t + t × v).
    dual = np.empty((b, 4))
    t, w, v = rigid[:, :3, 3], quat[:, :1], quat[:, 1:]
    dual[:, 0] = -0.5 * np.einsum("bi,bi->b", t, v)
    dual[:, 1:] = 0.5 * (w * t + _cross(t, v))
    return BoneMotors(quat, dual, rigid, scaled, scale)


def _dqs_table(bones):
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


def _signed_table(table, sign, scaled):
    """``table`` with each bone's sign-flipped rows (all but the scale matrix) times its sign."""
    if (sign > 0).all():
        return table
    signed = table.copy()
    rows = _FLIPPED_ROWS if scaled else table.shape[1]
    signed[:, :rows] *= sign[:, None].astype(np.float32)
    return signed


def _lbs_table(deform):
    """float32 (B, 12): the 3×4 deform matrices, column-major (3 entries per column)."""
    return np.ascontiguousarray(deform[:, :3, :4].transpose(0, 2, 1).reshape(-1, 12), dtype=np.float32)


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


def _lbs_chunk(ws, layout, c, table, s, e, k, want_normals, dst, ndst, summed=None):
    """LBS of chunk c (vertices s..e, inputs in ws.p5, ws.n5) into dst and ndst (3, n)."""
    idx, wgt = layout._slot_indices, layout._slot_weights
    acc, gat = ws.acc[:12], ws.gat[:12]
    dense = layout._dense[c]
    if summed is not None:  # the weighted sum, already made (blend: with DQS's rows)
        acc = summed
    elif dense is not None:
        np.matmul(table[dense[0]].T, dense[1], out=acc)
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
        # n' = cof(A) n = (a1 × a2) nx + (a2 × a0) ny + (a0 × a1) nz.
        c5, n5, nrm, t3b = ws.c5, ws.n5, ws.nrm, ws.t3b
        for c in range(3):
            np.copyto(c5[c, 0:3], acc[3 * c : 3 * c + 3])
            np.copyto(c5[c, 3:5], c5[c, 0:2])
        _cross5(c5[1], c5[2], nrm, t3)
        np.multiply(nrm, n5[0], out=nrm)
        for a, b, comp in ((2, 0, 1), (0, 1, 2)):
            _cross5(c5[a], c5[b], t3b, t3)
            np.multiply(t3b, n5[comp], out=t3b)
            np.add(nrm, t3b, out=nrm)
        _unit(nrm, n5, ws, ndst)


def _dqs_chunk(ws, layout, c, table, scaled, flip, s, e, k, want_normals, dst, ndst, summed=None):
    """DQS of chunk c (vertices s..e, inputs in ws.p5, ws.n5) into dst and ndst (3, n).

    ``flip``: do the hemisphere test (else every slot is known to enter positive).
    ``summed``: the (rows, n) weighted sum of the bone rows, already made (only without flips).
    """
    idx, wgt = layout._slot_indices, layout._slot_weights
    rows = table.shape[1]
    flipped = _FLIPPED_ROWS if scaled else rows
    acc, gat = ws.acc[:rows], ws.gat[:rows]
    dot, w, t4, t3 = ws.dot, ws.wgt, ws.t4, ws.t3
    dense = None if flip else layout._dense[c]
    if summed is not None:
        acc = summed
    elif dense is not None:  # no flips: the plain weighted sum, one matrix product
        np.matmul(table[dense[0]].T, dense[1], out=acc)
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
        n5, nrm = ws.n5, ws.nrm
        src5 = n5
        if scaled:
            # cof(S) n with S the unflipped blend of the scale matrices, columns in rows 24..32.
            c5, t3c = ws.c5, ws.t3c
            for c in range(3):
                np.copyto(c5[c, 0:3], acc[24 + 3 * c : 27 + 3 * c])
                np.copyto(c5[c, 3:5], c5[c, 0:2])
            _cross5(c5[1], c5[2], e5[0:3], t3)
            np.multiply(e5[0:3], n5[0], out=e5[0:3])
            for a, b, comp in ((2, 0, 1), (0, 1, 2)):
                _cross5(c5[a], c5[b], t3c, t3)
                np.multiply(t3c, n5[comp], out=t3c)
                np.add(e5[0:3], t3c, out=e5[0:3])
            np.copyto(e5[3:5], e5[0:2])
            src5 = e5
        # Rotate: |q|² n + 2 (w u + v × u), u = v × n; the scale goes in the normalisation.
        u5 = ws.c5[0]
        _cross5(v5, src5, u5[0:3], t3)
        np.copyto(u5[3:5], u5[0:2])
        np.multiply(u5[0:3], q[0], out=nrm)
        _cross5(v5, u5, t3, ws.t3b)
        np.add(nrm, t3, out=nrm)
        np.multiply(nrm, 2.0, out=nrm)
        np.multiply(src5[0:3], ln, out=t3)
        np.add(nrm, t3, out=nrm)
        _unit(nrm, n5, ws, ndst)


def _rest_rows(layout, points, normals):
    """Copies of the rest rows of the vertices that stay put (before an in-place run)."""
    rv = layout.rest_vertices
    return rv, points[rv], (normals[rv] if normals is not None else None)


def _restore_rest(saved, out, normals_out):
    """Vertices with total weight ≤ 1e-4 stay at rest."""
    rv, rest_points, rest_normals = saved
    if len(rv):
        out[rv] = rest_points
        if normals_out is not None:
            normals_out[rv] = rest_normals


def _prepare(layout, points, normals, out, normals_out):
    if not isinstance(layout, SkinLayout):
        raise ValueError(f"layout must be a SkinLayout (see SkinLayout.from_weights), got {type(layout).__name__}")
    n = layout.vertex_count
    points = _vectors(points, "points", n)
    out = _output(out, "out", n)
    if normals is not None:
        normals = _vectors(normals, "normals", n)
        normals_out = _output(normals_out, "normals_out", n)
    else:
        normals_out = None
    return points, normals, out, normals_out


def _targets(ws, out, normals_out, order, s, e):
    """Where a chunk's last operation writes: transposed (3, n) views of the output rows, or,
    in sorted order, buffers that :func:`_scatter` then puts in place."""
    if order is None:
        return out[s:e].T, (normals_out[s:e].T if normals_out is not None else None)
    return ws.store, (ws.store_n if normals_out is not None else None)


def _scatter(ws, out, normals_out, order, s, e):
    if order is not None:
        out[order[s:e]] = ws.store.T
        if normals_out is not None:
            normals_out[order[s:e]] = ws.store_n.T


def _chunk_runner(layout, points, normals, out, normals_out, body):
    """The per-chunk kernel: load the inputs, ``body(ws, c, s, e, k, dst, ndst)``, store."""
    order = layout._order
    want = normals is not None

    def kernel(ws, c, s, e, k):
        _load(ws, points, ws.p5, order, s, e)
        if want:
            _load(ws, normals, ws.n5, order, s, e)
        dst, ndst = _targets(ws, out, normals_out, order, s, e)
        body(ws, c, s, e, k, dst, ndst)
        _scatter(ws, out, normals_out, order, s, e)

    return kernel


# ------------------------------------------------------------------------------------------------
# Public kernels
# ------------------------------------------------------------------------------------------------


def lbs(layout, points, deform, normals=None, *, out=None, normals_out=None):
    """Linear blend skinning, as Blender's Armature modifier with Preserve Volume off.

    Parameters
    ----------
    layout : SkinLayout
    points : (N, 3) float32
        Rest positions, in the space of ``deform``.
    deform : (B, 4, 4) float
        Deform matrices (rest point -> posed point).
    normals : (N, 3) float32, optional
        Rest normals (unit).
    out, normals_out : (N, 3) float32 C-contiguous arrays, optional
        Where to write the results (no allocation per frame).

    Returns
    -------
    points : (N, 3) float32
        ``p + Σ wᵢ (Mᵢ p − p) / Σ wᵢ``; vertices with Σ w ≤ 1e-4 unchanged.
    normals : (N, 3) float32 or None
        Unit normals transformed by the blended matrix's inverse transpose; None when
        ``normals`` is None.
    """
    points, normals, out, normals_out = _prepare(layout, points, normals, out, normals_out)
    deform = _matrices(deform, "deform", layout.bone_count)
    table = _lbs_table(deform)
    want = normals is not None

    def body(ws, c, s, e, k, dst, ndst):
        _lbs_chunk(ws, layout, c, table, s, e, k, want, dst, ndst)

    saved = _rest_rows(layout, points, normals)
    layout._run(_chunk_runner(layout, points, normals, out, normals_out, body), "lbs")
    _restore_rest(saved, out, normals_out)
    return out, normals_out


def dqs(layout, points, deform, rest, normals=None, *, out=None, normals_out=None):
    """Dual-quaternion skinning, as Blender's Armature modifier with Preserve Volume on.

    Parameters
    ----------
    layout : SkinLayout
    points : (N, 3) float32
        Rest positions, in the space of ``deform`` and ``rest``.
    deform : (B, 4, 4) float
        Deform matrices (rest point -> posed point).
    rest : (B, 4, 4) float
        The bones' rest matrices (``bone.matrix_local``), for the scale branch.
    normals : (N, 3) float32, optional
        Rest normals (unit).
    out, normals_out : (N, 3) float32 C-contiguous arrays, optional
        Where to write the results.

    Returns
    -------
    points : (N, 3) float32
    normals : (N, 3) float32 or None
        Unit normals rotated by the blended rotation (times the inverse transpose of the
        blended scale where bones are scaled).

    See the module docstring for the exact rules (order-dependent sign flips, scale pivot).
    """
    points, normals, out, normals_out = _prepare(layout, points, normals, out, normals_out)
    deform = _matrices(deform, "deform", layout.bone_count)
    bones = bone_motors(deform, rest)
    table, scaled = _dqs_table(bones)
    flips = layout._flip_chunks(bones.quat)
    signed = _signed_table(table, layout._hemispheres(bones.quat), scaled)  # chunks without flips
    ltable = _lbs_table(deform)
    want = normals is not None

    def body(ws, c, s, e, k, dst, ndst):
        if k == 1:  # one bone per vertex: DQS is that bone's matrix (the pivot fix makes it so)
            _lbs_chunk(ws, layout, c, ltable, s, e, k, want, dst, ndst)
        else:
            _dqs_chunk(ws, layout, c, table if flips[c] else signed, scaled, flips[c], s, e, k, want, dst, ndst)

    saved = _rest_rows(layout, points, normals)
    layout._run(_chunk_runner(layout, points, normals, out, normals_out, body), "dqs")
    _restore_rest(saved, out, normals_out)
    return out, normals_out


def blend(layout, points, deform, rest, factor, normals=None, *, out=None, normals_out=None):
    """Per-vertex blend between LBS (factor 0) and DQS (factor 1), Maya's "weight blended".

    Positions are ``(1 − f) p_lbs + f p_dqs`` and normals ``unit((1 − f) n_lbs + f n_dqs)``,
    each skin computed completely (as :func:`lbs` and :func:`dqs`) before blending.

    Parameters
    ----------
    factor : (N,) float in [0, 1]
        Per-vertex blend factor (e.g. a vertex group's weights).

    Other parameters and the return value are as for :func:`dqs`. ``factor`` outside [0, 1],
    NaN, or of the wrong shape raises ValueError.
    """
    points, normals, out, normals_out = _prepare(layout, points, normals, out, normals_out)
    n = layout.vertex_count
    factor = np.asarray(factor)
    if factor.shape != (n,):
        raise ValueError(f"factor must have shape ({n},), got {factor.shape}")
    if not (np.issubdtype(factor.dtype, np.floating) or np.issubdtype(factor.dtype, np.integer)):
        raise ValueError(f"factor must be numeric, got dtype {factor.dtype}")
    factor = np.ascontiguousarray(factor, dtype=np.float32)
    if n and not (factor.min() >= 0.0 and factor.max() <= 1.0):
        raise ValueError("factor must lie in [0, 1] (and not be NaN)")
    deform = _matrices(deform, "deform", layout.bone_count)
    bones = bone_motors(deform, rest)
    dtable, scaled = _dqs_table(bones)
    flips = layout._flip_chunks(bones.quat)
    signed = _signed_table(dtable, layout._hemispheres(bones.quat), scaled)  # chunks without flips
    ltable = _lbs_table(deform)
    both = np.concatenate([ltable, signed], axis=1)  # one product sums the rows of both skins
    want = normals is not None
    order = layout._order

    def body(ws, c, s, e, k, dst, ndst):
        if order is None:
            f = factor[s:e]
        else:
            f = np.take(factor, order[s:e], out=ws.factor, mode="clip")
        if k == 1 or f.max() == 0.0:  # one bone per vertex: LBS and DQS agree
            _lbs_chunk(ws, layout, c, ltable, s, e, k, want, dst, ndst)
        elif f.min() == 1.0:
            _dqs_chunk(ws, layout, c, dtable if flips[c] else signed, scaled, flips[c], s, e, k, want, dst, ndst)
        else:
            dense = None if flips[c] else layout._dense[c]
            lsum = dsum = None
            if dense is not None:
                summed = ws.both[: both.shape[1]]
                np.matmul(both[dense[0]].T, dense[1], out=summed)
                lsum, dsum = summed[:12], summed[12:]
            _dqs_chunk(
                ws, layout, c, dtable if flips[c] else signed, scaled, flips[c], s, e, k, want, ws.dqs, ws.dqs_n, dsum
            )
            _lbs_chunk(ws, layout, c, ltable, s, e, k, want, ws.lbs, ws.lbs_n, lsum)
            # lbs + f (dqs − lbs)
            np.subtract(ws.dqs, ws.lbs, out=ws.dqs)
            np.multiply(ws.dqs, f, out=ws.dqs)
            np.add(ws.lbs, ws.dqs, out=dst)
            if want:
                np.subtract(ws.dqs_n, ws.lbs_n, out=ws.dqs_n)
                np.multiply(ws.dqs_n, f, out=ws.dqs_n)
                np.add(ws.lbs_n, ws.dqs_n, out=ws.nrm)
                _unit(ws.nrm, ws.n5, ws, ndst)

    saved = _rest_rows(layout, points, normals)
    layout._run(_chunk_runner(layout, points, normals, out, normals_out, body), "blend")
    _restore_rest(saved, out, normals_out)
    return out, normals_out


# ------------------------------------------------------------------------------------------------
# Explicit influence limit
# ------------------------------------------------------------------------------------------------


def limit_influences(indices, weights, k):
    """Keep the ``k`` heaviest influences of each vertex and renormalise them to sum to 1.

    An explicit option only: the kernels never limit influences themselves (Blender's modifier
    uses them all). The kept influences stay in their original slot order (which DQS's sign
    flips depend on); ties keep the earlier slot. Vertices whose weights are all 0 keep zeros.

    Parameters
    ----------
    indices : (N, m) int
    weights : (N, m) float, ≥ 0, finite
    k : int ≥ 1

    Returns
    -------
    indices : (N, min(k, m)) int32
    weights : (N, min(k, m)) float32
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    indices = np.asarray(indices)
    weights = np.asarray(weights)
    if indices.ndim != 2 or indices.shape != weights.shape:
        raise ValueError(f"indices and weights must both have shape (N, m); got {indices.shape} and {weights.shape}")
    if not np.issubdtype(indices.dtype, np.integer):
        raise ValueError(f"indices must be integers, got dtype {indices.dtype}")
    weights = np.array(weights, dtype=np.float64)
    if not np.isfinite(weights).all():
        raise ValueError("weights contain NaN or Inf")
    if (weights < 0).any():
        raise ValueError("weights must not be negative")
    n, m = weights.shape
    kk = min(int(k), m)
    # Heaviest first, earlier slot first among equals; then back to slot order.
    rank = np.argsort(-weights, axis=1, kind="stable")[:, :kk]
    keep = np.sort(rank, axis=1)
    w = np.take_along_axis(weights, keep, axis=1)
    total = w.sum(axis=1, keepdims=True)
    w = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
    return np.take_along_axis(indices, keep, axis=1).astype(np.int32), w.astype(np.float32)
