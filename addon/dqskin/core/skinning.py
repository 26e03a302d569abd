# SPDX-License-Identifier: GPL-3.0-or-later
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

DQS, per bone (``mat4_to_dquat(basemat=rest, mat=deform)``), see :func:`dqskin.core.dquat.bone_dual_quats`:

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
Once per bind, :class:`~dqskin.core.layout.SkinLayout` stores slot-major ``(k, N)`` bone
indices and weights (zero slots compacted away, order kept), the weights relative to each
vertex's first one, the chunks of 8192 vertices (by decreasing influence count when counts
vary), the bone pairs that share a vertex in each chunk, and, for each chunk whose vertices use
few bones, its weights as a dense bone-by-vertex float32 matrix (see :mod:`dqskin.core.layout`).

Per frame, each public function here runs the same three steps: ``_prepare`` (check the
inputs, make the outputs), ``_execute`` (save the rest rows, run a per-chunk kernel of
:mod:`dqskin.core.kernels` on every chunk over the threads of :mod:`dqskin.core.threads`, put
the rest rows back). The kernels read one small float32 bone table, gather whole table rows per
slot (or, where a chunk has dense weights and cannot flip, take one matrix product
``table[bones].T @ W``) and write straight into the (N, 3) output. DQS's hemisphere test runs
only in chunks where two bones sharing a vertex stay 90° or more apart as quaternions (180° as
rotations) even after each bone's quaternion is given the sign that puts it in its neighbours'
hemisphere (``SkinLayout._hemispheres``); elsewhere the test would flip exactly the bones signed
opposite to the first, so those chunks blend the signed quaternions with no test. Chunks whose
vertices all have one influence take the bone's matrix, which is what DQS gives for a single
bone. There is no Python loop over vertices: the loops are over chunks and over the k influence
slots. A layout owns its buffers: do not use one layout from two threads at once.

Building blocks for other skins
-------------------------------
:func:`rotations` gives each vertex's blended unit rotation quaternion (N, 4) with DQS's sign
rule, and :func:`lbs` of any per-vertex points (e.g. centres of rotation, ``lbs(layout,
centers, deform)``) gives their linear blend: together the per-frame step of Centers of
Rotation skinning, ``v' = R(q_i) (v − p*_i) + LBS(p*_i)``.
"""

import numpy as np

from . import checks, kernels
from .dquat import bone_dual_quats
from .layout import WEIGHT_EPSILON, SkinLayout
from .threads import run

__all__ = [
    "WEIGHT_EPSILON",
    "SkinLayout",
    "lbs",
    "dqs",
    "blend",
    "rotations",
    "limit_influences",
]


# ------------------------------------------------------------------------------------------------
# The one per-call path: prepare, run the chunks, restore the rest vertices
# ------------------------------------------------------------------------------------------------


def _output(out, name, n, width=3):
    if out is None:
        return np.empty((n, width), dtype=np.float32)
    if not isinstance(out, np.ndarray) or out.shape != (n, width) or out.dtype != np.float32:
        raise ValueError(f"{name} must be a float32 array of shape ({n}, {width})")
    if not out.flags.c_contiguous:
        raise ValueError(f"{name} must be C-contiguous")
    return out


def _check_layout(layout):
    if not isinstance(layout, SkinLayout):
        raise ValueError(f"layout must be a SkinLayout (see SkinLayout.from_weights), got {type(layout).__name__}")


def _prepare(layout, points, normals, out, normals_out):
    """Checked (points, normals, out, normals_out): (N, 3) float32 C-contiguous (normals and
    normals_out None when no normals are asked for); outputs allocated when not given."""
    _check_layout(layout)
    n = layout.vertex_count
    points = checks.vectors(points, "points", n, np.float32, check_finite=False)
    out = _output(out, "out", n)
    if normals is not None:
        normals = checks.vectors(normals, "normals", n, np.float32, check_finite=False)
        normals_out = _output(normals_out, "normals_out", n)
    else:
        normals_out = None
    return points, normals, out, normals_out


def _deform(layout, deform):
    return checks.matrices(deform, "deform", layout.bone_count)


def _run(layout, kernel, kind):
    """Call ``kernel(ws, chunk, start, stop, slots)`` on every chunk of ``layout``, spread over
    threads (:func:`dqskin.core.threads.run`, timed per ``kind``); ``ws`` is the worker's
    :class:`~dqskin.core.kernels.Workspace`, kept in the layout."""
    chunks, size = layout._chunks, layout._chunk

    def task(worker, c):
        s, e, k = chunks[c]
        key = worker if e - s == size else ("tail", e - s)
        with layout._lock:
            ws = layout._workspaces.get(key)
            if ws is None:
                ws = layout._workspaces[key] = kernels.Workspace(e - s)
        # A finite pose may still overflow float32 (a bone moved 1e30 away): the result then holds
        # Inf or NaN, which every caller that writes refuses, naming the vertex. numpy's warnings
        # (per thread) would only add console noise.
        with np.errstate(over="ignore", invalid="ignore"):
            kernel(ws, c, s, e, k)

    run(len(chunks), task, layout._threads, layout._thread_stats, kind)


def _execute(layout, prepared, body, kind, load_points=True):
    """Run ``body(ws, c, s, e, k, dst, ndst)`` on every chunk; vertices with total weight ≤ 1e-4
    keep their rest rows (saved first: the call may run in place). Returns (out, normals_out).
    ``load_points=False``: the chunks' points are not loaded into ``ws.p5`` (a body that reads
    what it needs of them elsewhere loads them itself where it must)."""
    points, normals, out, normals_out = prepared
    rv = layout.rest_vertices
    rest_points = points[rv]
    rest_normals = normals[rv] if normals is not None else None
    run_kernel = kernels.chunk_runner(layout, points if load_points else None, normals, out, normals_out, body)
    _run(layout, run_kernel, kind)
    if len(rv):
        out[rv] = rest_points
        if normals_out is not None:
            normals_out[rv] = rest_normals
    return out, normals_out


def _dqs_frame(layout, deform, rest):
    deform = _deform(layout, deform)
    return kernels.DqsFrame(layout, deform, bone_dual_quats(deform, rest))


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
    prepared = _prepare(layout, points, normals, out, normals_out)
    table = kernels.lbs_table(_deform(layout, deform))
    want = normals is not None

    def body(ws, c, s, e, k, dst, ndst):
        kernels.lbs_chunk(ws, layout, c, table, s, e, k, want, dst, ndst)

    return _execute(layout, prepared, body, "lbs")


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
    prepared = _prepare(layout, points, normals, out, normals_out)
    frame = _dqs_frame(layout, deform, rest)
    want = normals is not None

    def body(ws, c, s, e, k, dst, ndst):
        if k == 1:  # one bone per vertex: DQS is that bone's matrix (the pivot fix makes it so)
            kernels.lbs_chunk(ws, layout, c, frame.lbs, s, e, k, want, dst, ndst)
        else:
            table = frame.for_chunk(c)
            kernels.dqs_chunk(ws, layout, c, table, frame.scaled, frame.flips[c], s, e, k, want, dst, ndst)

    return _execute(layout, prepared, body, "dqs")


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
    prepared = _prepare(layout, points, normals, out, normals_out)
    n = layout.vertex_count
    factor = np.asarray(factor)
    if factor.shape != (n,):
        raise ValueError(f"factor must have shape ({n},), got {factor.shape}")
    factor = np.ascontiguousarray(checks.numeric(factor, "factor", f"an ({n},) array"), dtype=np.float32)
    if n and not (factor.min() >= 0.0 and factor.max() <= 1.0):
        raise ValueError("factor must lie in [0, 1] (and not be NaN)")
    frame = _dqs_frame(layout, deform, rest)
    both = np.concatenate([frame.lbs, frame.signed], axis=1)  # one product sums the rows of both skins
    want = normals is not None
    order = layout._order

    def body(ws, c, s, e, k, dst, ndst):
        f = factor[s:e] if order is None else np.take(factor, order[s:e], out=ws.factor, mode="clip")
        kernels.blend_chunk(ws, layout, c, frame, both, f, s, e, k, want, dst, ndst)

    return _execute(layout, prepared, body, "blend")


def rotations(layout, deform, rest, *, out=None):
    """Each vertex's blended unit rotation quaternion, with DQS's sign rule.

    ``q_i = normalize(Σ_j ± w_ij q_j)``: the bones' rotation quaternions of :func:`dqs` (Blender's
    ``mat4_to_dquat``, the rigid part for bones with scale), added in the vertex's slot order with
    Blender's hemisphere test, exactly as :func:`dqs` adds them; then made unit. Chunked and
    threaded like :func:`dqs`. With :func:`lbs` of per-vertex points this makes the per-frame step
    of Centers of Rotation skinning: ``v' = R(q_i) (v − p*_i) + lbs(layout, p*, deform)_i``.

    Parameters
    ----------
    layout : SkinLayout
    deform, rest : (B, 4, 4) float
        As for :func:`dqs`.
    out : (N, 4) float32 C-contiguous array, optional
        Where to write the result.

    Returns
    -------
    (N, 4) float32
        Unit quaternions (w, x, y, z); their sign is not canonical (q and −q are one rotation).
        Vertices with Σ w ≤ 1e-4 get the identity (1, 0, 0, 0).
    """
    _check_layout(layout)
    n = layout.vertex_count
    out = _output(out, "out", n, 4)
    frame = _dqs_frame(layout, deform, rest)

    def body(ws, c, s, e, k, dst, ndst):
        kernels.rotation_chunk(ws, layout, c, frame, s, e, k, dst)

    _run(layout, kernels.chunk_runner(layout, None, None, out, None, body), "rotations")
    out[layout.rest_vertices] = (1.0, 0.0, 0.0, 0.0)
    return out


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
    weights = np.array(checks.numeric(weights, "weights", "an (N, m) array"), dtype=np.float64)
    if not checks.all_finite(weights):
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
