# SPDX-License-Identifier: GPL-3.0-or-later
"""The bind: a mesh's weights, validated, in the slot-major layout the per-frame kernels read.

numpy only. :meth:`SkinLayout.from_weights` takes ``indices (N, k) int`` (bone of each influence
slot, in the vertex's own group order) and ``weights (N, k) float`` (0 in unused slots) for B
bones, and stores once per bind:

- ``_slot_indices`` (k, N) intp and ``_slot_weights`` (k, N) float32: zero slots compacted to the
  back (order kept: it decides DQS's sign flips), weights divided by the vertex's first one so
  slot 0 needs no multiplication (both skins ignore a per-vertex weight scale); ``_inv_total``
  (N,) float32 the reciprocal of the relative weights' sum (LBS divides by it);
- ``_order`` (N,) intp or None: the processing order (by decreasing influence count when counts
  vary, so a chunk runs only the slots its vertices use); ``_chunks``: (start, stop, slots) per
  chunk of 8192 vertices in that order; ``_first_is_one`` per chunk;
- ``_dense`` per chunk: ``(bones (u,) intp, W (u, n) float32)``, the chunk's weights as a dense
  bone-by-vertex matrix, or None when it uses more than min(32, max(16, 3k)) bones;
- the bone pairs sharing a vertex, per chunk, and a spanning forest of them (``_sign_tree``),
  along which :meth:`SkinLayout._hemispheres` gives each bone's quaternion the sign of its
  neighbours' hemisphere; :meth:`SkinLayout._flip_chunks` says which chunks still need DQS's
  running-sum sign test for a pose;
- ``_threads``, ``_thread_stats`` (the thread choosers of :mod:`dqskin.core.threads`, per kernel)
  and ``_workspaces`` (the kernels' preallocated buffers, one set per worker).

Vertices whose total weight is <= :data:`WEIGHT_EPSILON` (1e-4, Blender's ``contrib > 0.0001f``)
stay at rest: ``rest_vertices`` lists them.
"""

import threading

import numpy as np

from .checks import numeric, some
from .threads import THREADS

__all__ = ["WEIGHT_EPSILON", "SkinLayout"]

#: A vertex whose total weight is at most this stays at rest (Blender: ``contrib > 0.0001f``).
WEIGHT_EPSILON = 1e-4

# Vertices per chunk: the per-chunk working set (a few (8, n) float32 arrays) stays in L2.
_CHUNK = 8192
# A chunk whose vertices use at most this many bones (and at most max(16, 3k)) keeps a dense
# bone-by-vertex weight matrix: its weighted sums become one matrix product.
_DENSE_MAX_BONES = 32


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

    def __init__(self, indices, weights, bone_count, chunk=_CHUNK, threads=THREADS, sort=None):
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
        weights = np.array(numeric(weights, "weights", "an (N, k) array"), dtype=np.float32)
        bad = ~np.isfinite(weights)
        if bad.any():
            rows = np.flatnonzero(bad.any(axis=1))
            raise ValueError(f"weights contain NaN or Inf at vertices {some(rows)}")
        if (weights < 0).any():
            rows = np.flatnonzero((weights < 0).any(axis=1))
            raise ValueError(f"weights must not be negative; vertices {some(rows)} have negative weights")
        used = weights > 0
        out_of_range = used & ((indices < 0) | (indices >= bone_count))
        if out_of_range.any():
            rows = np.flatnonzero(out_of_range.any(axis=1))
            values = np.unique(indices[out_of_range])
            raise ValueError(
                f"bone indices {some(values)} at vertices {some(rows)} are outside "
                f"[0, {bone_count}) for {bone_count} bones"
            )
        indices = np.where(used, indices, 0).astype(np.int32)
        return cls(indices, weights, bone_count)

    def __repr__(self):
        return (
            f"SkinLayout(vertices={self.vertex_count}, influences={self.influence_count}, "
            f"bones={self.bone_count})"
        )

    # -- per-chunk precomputation: dense weights, shared bone pairs, hemisphere signs ---------------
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
