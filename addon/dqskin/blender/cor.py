# SPDX-License-Identifier: GPL-3.0-or-later
"""Centers of Rotation for a mesh's bind: computed once, kept with the .blend, reused everywhere.

The centres (``dqskin.core.cor.rotation_centers``) depend on the rest mesh and the weights
only, and take seconds on a character, so they are computed once per bind and kept:

- **Where:** the point attribute ``dqskin_cor_center`` (FLOAT_VECTOR, float32, mesh-local) of the
  user's Mesh, plus the ID property ``dqskin_cor`` of that Mesh (JSON: the signature below, when and
  how long the computation took, sigma and max_weight_distance). Both are saved with the file, so
  reopening it, or rendering it on another machine, reads them instead of computing (:data:`STATS`
  counts the computations). That attribute and its record are the only change to the user's mesh:
  positions, faces and vertex groups are never written, and a user's attribute of that name (another
  type than dqskin's) is refused, never overwritten or removed. They are a cache, rewritten whenever
  the bind or a setting differs: ``dqskin.blender.stack``'s CoR deformer takes them at Apply but reads
  a copy of its own (``gn_cor.CENTER_ATTRIBUTE``), so Compare or a Bake never changes what it renders.
- **A linked mesh** (from a library, or an override whose Mesh is the library's) cannot keep an
  attribute: its centres live in memory for the session (:func:`status` says ``"memory"``, the
  panel shows it) and are computed again after the file is reopened.
- **What they are computed from:** the rest mesh is the mesh's *stored* positions (with shape keys:
  the reference key, Blender's Basis), not the shape-key mix the Armature modifier deforms. The
  centres are a property of the bind pose and the weights; shape-key values are often animated
  (correctives), and a centre that followed them would cost a bind per frame. The per-frame
  kernel applies the centres to the shape-keyed vertices (``v' = R (v - p*) + LBS(p*)``): a shape
  key moves a vertex relative to its centre, as the modifier moves it under fixed weights.
  The triangles are the fan triangulation of the mesh's polygons (``core.cor.triangulate``).
- **When they are recomputed:** when the signature differs from the stored one. The signature is
  the bind's (``bind.signature``: vertex count, armature, deforming bones, bone groups, CRC of the
  packed weight slots), a CRC of the rest positions and of the polygons, and sigma and
  max_weight_distance. Whether to look is ``dqskin.blender.freshness``'s policy: a
  :class:`Centers` holder (one per Skinner) re-reads positions and polygons only after the
  depsgraph reported the Mesh updated since it last looked (a pose change never does), and a new
  bind (weights changed) has a new signature by itself.

The computation is split for the Bind operator, which runs it in a worker thread: :func:`prepare`
reads Blender data (main thread), :meth:`Job.run` is numpy only (any thread; ``progress`` may raise
to cancel, and then nothing was written), :meth:`Job.store` writes (main thread).
"""
import json
import threading
import time
import zlib

import numpy as np

from ..errors import SkinningError
from . import caches, freshness, mesh_io
from . import settings as _settings

__all__ = ("CENTER_ATTRIBUTE", "RECORD", "DEFAULT_SIGMA", "DEFAULT_MAX_WEIGHT_DISTANCE", "STATS", "Job",
           "prepare", "stored_centers", "centers", "status", "remove", "settings_of", "Centers")

CENTER_ATTRIBUTE = "dqskin_cor_center"  # (the CoR stack keeps a copy of its own: gn_cor.CENTER_ATTRIBUTE)
RECORD = "dqskin_cor"
DEFAULT_SIGMA = 0.1
DEFAULT_MAX_WEIGHT_DISTANCE = 0.1
_VERSION = 1

#: How many times centres were computed (``Job.run`` completed) in this process: tests assert
#: that a reopened file computes none.
STATS = {"computed": 0}

# Mesh session_uid -> (signature JSON, centres (N, 3) float32, record dict): linked meshes only.
_MEMORY = {}
caches.register(_MEMORY.clear)


def settings_of(mesh_object):
    """``(sigma, max_weight_distance)`` from the add-on's ``Object.dqskin``, registered or as saved
    (:mod:`dqskin.blender.settings`; defaults where none are stored; ``cor_subdivide`` off means no
    subdivision, None)."""
    # As float32, the precision the properties are stored in: the registered add-on reads 0.1 as
    # 0.10000000149011612, a process without it (render.py, a farm worker) the default 0.1, and the
    # centres' signature must be the same in both, or every such process binds again.
    sigma = float(np.float32(_settings.value(mesh_object, "cor_sigma", DEFAULT_SIGMA)))
    distance = float(np.float32(_settings.value(mesh_object, "cor_max_weight_distance", DEFAULT_MAX_WEIGHT_DISTANCE)))
    if not _settings.value(mesh_object, "cor_subdivide", True):
        distance = None
    return sigma, distance


def _is_linked(mesh):
    return mesh.library is not None or getattr(mesh, "override_library", None) is not None


def _uid(mesh):
    return getattr(mesh, "session_uid", None) or mesh.as_pointer()


def _rest_positions(mesh):
    """The stored positions (N, 3) float32: the reference key's with shape keys, else the mesh's."""
    key = mesh.shape_keys
    if key is not None and key.reference_key is not None:
        block = key.reference_key
        source = getattr(block, "points", None)
        source = block.data if source is None else source
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        source.foreach_get("co", co)
        return co.reshape(-1, 3)
    return mesh_io.read_positions(mesh)


def _polygons(mesh):
    polygons = mesh.polygons
    starts = np.empty(len(polygons), dtype=np.int32)
    totals = np.empty(len(polygons), dtype=np.int32)
    polygons.foreach_get("loop_start", starts)
    polygons.foreach_get("loop_total", totals)
    loops = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    return starts, totals, loops


def _signature(bind, positions, polygons, sigma, distance):
    geometry = zlib.crc32(np.ascontiguousarray(positions, dtype=np.float32).tobytes())
    for array in polygons:
        geometry = zlib.crc32(array.tobytes(), geometry)
    return json.dumps([_VERSION, list(bind.signature), geometry, sigma, distance])


class Job:
    """One computation of a mesh's centres: arrays read by :func:`prepare`, no Blender data.

    ``signature`` (str), ``centers`` ((N, 3) float32 after :meth:`run`, else None), ``seconds``.
    """

    def __init__(self, mesh_name, signature, positions, polygons, indices, weights, sigma, distance):
        self.mesh_name = mesh_name
        self.signature = signature
        self.positions = positions
        self.polygons = polygons
        self.indices, self.weights = indices, weights
        self.sigma, self.distance = sigma, distance
        self.centers = None
        self.seconds = 0.0
        self.computed_at = 0.0

    def run(self, progress=None):
        """Compute the centres (numpy only: safe in a worker thread). An exception raised by
        ``progress(fraction)`` stops the computation and propagates; nothing is kept."""
        from ..core import cor as core_cor

        start = time.perf_counter()
        try:
            triangles = core_cor.triangulate(*self.polygons)
            result = core_cor.rotation_centers(
                self.positions.astype(np.float64), triangles, self.indices, self.weights,
                sigma=self.sigma, max_weight_distance=self.distance, progress=progress,
            )
        except ValueError as exc:
            raise SkinningError(f"{self.mesh_name}: cannot compute the centres of rotation: {exc}") from exc
        centers = np.ascontiguousarray(result, dtype=np.float32)
        if not np.isfinite(centers).all():  # never written into Blender data
            raise SkinningError(f"{self.mesh_name}: the centres of rotation came out NaN or Inf; check the weights")
        self.seconds = time.perf_counter() - start
        self.computed_at = time.time()
        self.centers = centers
        STATS["computed"] += 1
        return centers

    def record(self, where):
        return {
            "signature": self.signature,
            "computed_at": self.computed_at,
            "seconds": self.seconds,
            "sigma": self.sigma,
            "max_weight_distance": self.distance,
            "vertices": int(len(self.positions)),
            "where": where,
        }

    def store(self, mesh_object):
        """Keep the centres: the attribute and record on the Mesh, or in memory for a linked mesh.
        Returns ``"file"`` or ``"memory"``."""
        if self.centers is None:
            raise ValueError("Job.store before Job.run")
        mesh = mesh_object.data
        if len(mesh.vertices) != len(self.centers):
            raise SkinningError(f"{mesh_object.name}: the mesh changed while its centres were computed; bind again")
        if _is_linked(mesh):
            _MEMORY[_uid(mesh)] = (self.signature, self.centers, self.record("memory"))
            return "memory"
        _refuse_a_users_attribute(mesh_object)
        attribute = mesh.attributes.get(CENTER_ATTRIBUTE)
        if attribute is None:
            attribute = mesh.attributes.new(CENTER_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
        attribute.data.foreach_set("vector", self.centers.ravel())
        mesh[RECORD] = json.dumps(self.record("file"))
        return "file"


def _refuse_a_users_attribute(mesh_object):
    """SkinningError when the mesh has an attribute named ``dqskin_cor_center`` that dqskin did not write
    (no record of the engine's beside it, or another type or domain than its float vectors on points): it
    is the user's, never overwritten. (A CoR stack of an earlier dqskin wrote given centres there without
    the record; :func:`dqskin.blender.stack.upgrade_centres` gives such a stack its own copy at load.)"""
    mesh = mesh_object.data
    attribute = mesh.attributes.get(CENTER_ATTRIBUTE) if not _is_linked(mesh) else None
    if attribute is not None and (attribute.data_type != "FLOAT_VECTOR" or attribute.domain != "POINT"
                                  or RECORD not in mesh):
        raise SkinningError(f"{mesh_object.name}: its attribute '{CENTER_ATTRIBUTE}' has the name DQ Skin keeps "
                            "the centres of rotation in, and DQ Skin did not write it; rename it, then try again")


def prepare(mesh_object, bind, sigma=None, max_weight_distance=None):
    """A :class:`Job` for ``bind`` (a ``dqskin.blender.bind.Bind`` of ``mesh_object``), reading the
    rest positions and polygons now (main thread). ``sigma`` / ``max_weight_distance`` default to
    :func:`settings_of`."""
    _refuse_a_users_attribute(mesh_object)  # (before seconds of work, not after)
    default_sigma, default_distance = settings_of(mesh_object)
    sigma = default_sigma if sigma is None else float(sigma)
    distance = default_distance if max_weight_distance is None else max_weight_distance
    mesh = mesh_object.data
    positions = mesh_io.finite_positions(mesh_object, _rest_positions(mesh), "bind again", shape_keys=False)
    polygons = _polygons(mesh)
    signature = _signature(bind, positions, polygons, sigma, distance)
    return Job(mesh_object.name, signature, positions, polygons, bind.indices, bind.weights, sigma, distance)


def _record(mesh):
    if _is_linked(mesh):
        held = _MEMORY.get(_uid(mesh))
        return held[2] if held is not None else None
    raw = mesh.get(RECORD)
    if not raw:
        return None
    try:
        record = json.loads(raw)
    except (TypeError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def stored_centers(mesh_object, signature):
    """The kept centres (N, 3) float32 when their signature is ``signature``, else None."""
    mesh = mesh_object.data
    if _is_linked(mesh):
        held = _MEMORY.get(_uid(mesh))
        return held[1] if held is not None and held[0] == signature else None
    record = _record(mesh)
    attribute = mesh.attributes.get(CENTER_ATTRIBUTE)
    if record is None or record.get("signature") != signature or attribute is None:
        return None
    if attribute.data_type != "FLOAT_VECTOR" or attribute.domain != "POINT":
        return None
    out = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    attribute.data.foreach_get("vector", out)
    out = out.reshape(-1, 3)
    return out if np.isfinite(out).all() else None


def centers(mesh_object, bind, sigma=None, max_weight_distance=None, progress=None):
    """The centres (N, 3) float32 of ``bind``: the kept ones when still valid, else computed (with
    ``progress(fraction)``, see :meth:`Job.run`) and kept."""
    job = prepare(mesh_object, bind, sigma, max_weight_distance)
    held = stored_centers(mesh_object, job.signature)
    if held is not None:
        return held
    job.run(progress)
    job.store(mesh_object)
    return job.centers


def status(mesh_object, bind_signature=None):
    """What the panel shows: None when no centres are kept, else a dict with ``computed_at`` (epoch
    seconds), ``seconds``, ``where`` (``"file"`` or ``"memory"``) and ``current`` (False when
    ``bind_signature``, a bind's signature as JSON, is not the one they were computed for)."""
    record = _record(mesh_object.data)
    if record is None:
        return None
    sigma, distance = settings_of(mesh_object)
    current = record.get("sigma") == sigma and record.get("max_weight_distance") == distance
    if current and bind_signature:
        try:
            current = json.loads(record["signature"])[1] == json.loads(bind_signature)
        except (KeyError, TypeError, ValueError, IndexError):
            current = False
    return dict(computed_at=float(record.get("computed_at", 0.0)), seconds=float(record.get("seconds", 0.0)),
                where=record.get("where", "file"), current=current)


def remove(mesh_object):
    """Remove the kept centres (the attribute, the record, or the memory entry)."""
    mesh = mesh_object.data
    _MEMORY.pop(_uid(mesh), None)
    if _is_linked(mesh):
        return
    if RECORD not in mesh:  # (an attribute of that name without the record is a user's, or an earlier stack's)
        return
    attribute = mesh.attributes.get(CENTER_ATTRIBUTE)
    if attribute is not None:
        mesh.attributes.remove(attribute)
    del mesh[RECORD]


class Centers:
    """A Skinner's hold on its mesh's centres: reused while neither the bind nor (by the freshness
    policy) the Mesh changed, else looked up again (read from the file, or computed and kept)."""

    def __init__(self):
        self._watch = freshness.Watch()
        self._key = None
        self._centers = None

    def clear(self):
        self._key = self._centers = None
        self._watch.forget()

    def get(self, mesh_object, bind):
        sigma, distance = settings_of(mesh_object)
        key = (json.dumps(list(bind.signature)), sigma, distance)
        if self._centers is not None and key == self._key and not self._watch.may_have_changed(mesh_object):
            return self._centers
        token = self._watch.token(mesh_object)
        self._centers = centers(mesh_object, bind, sigma, distance)
        self._key = key
        self._watch.verified(mesh_object, token)
        return self._centers


def job_if_needed(mesh_object, bind, sigma=None, max_weight_distance=None):
    """The :class:`Job` that computes ``bind``'s centres, or None when the kept ones are still this
    bind's (nothing to compute)."""
    job = prepare(mesh_object, bind, sigma, max_weight_distance)
    return None if stored_centers(mesh_object, job.signature) is not None else job


class _Cancelled(Exception):
    """Raised by the worker's progress callback once Esc was pressed."""


class CenterWorker:
    """``dqskin.blender.cor.Job.run`` in a thread, so Blender's UI stays live.

    ``fraction`` follows the job's progress; :meth:`cancel` makes the next progress call raise, so
    the job stops within one chunk and nothing is kept. ``done`` once the thread ended; then
    ``error`` is None (finished), a :class:`_Cancelled`, or the exception the job raised.

    Measured (bpy 5.0, 125k vertices, the chain rig subdivided twice, 1.5 s): the main thread
    waited at most 29 ms for the GIL, and the longest gap between progress calls, so the longest
    wait for Esc to take effect, was 0.7 s. A child process instead (tried) frees the GIL entirely
    and can be killed at once, but costs 1.2 s more per bind (start-up, numpy import, arrays through
    files) and needs an interpreter with numpy, which Debian's Blender 3.4 does not have.
    """

    def __init__(self, job):
        self.job = job
        self.fraction = 0.0
        self.error = None
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dqskin CoR bind", daemon=True)

    def start(self):
        self._thread.start()
        return self

    def _progress(self, fraction):
        if self._cancel.is_set():
            raise _Cancelled()
        self.fraction = fraction

    def _run(self):
        try:
            self.job.run(progress=self._progress)
        except BaseException as exc:  # handed to the main thread, which reports it
            self.error = exc

    def cancel(self):
        self._cancel.set()

    @property
    def cancelled(self):
        return isinstance(self.error, _Cancelled)

    @property
    def done(self):
        return not self._thread.is_alive()

    def join(self, timeout=None):
        self._thread.join(timeout)
