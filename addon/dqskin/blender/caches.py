# SPDX-License-Identifier: GPL-3.0-or-later
"""One switch for every module-level cache of the bridge.

A module that keeps state between calls (binds, skinners, rest data, scratch meshes) registers
a function that empties it: ``caches.register(clear)``. :func:`clear_caches` runs them all; the
add-on calls it on file load and on unregister, so no cache outlives the data it describes.
This module imports nothing of dqskin, so any module may register here without a cycle.
"""

__all__ = ("register", "clear_caches")

_CLEARERS = []


def register(clear):
    """Add ``clear`` (a callable taking no argument) to what :func:`clear_caches` runs; returns it."""
    if clear not in _CLEARERS:
        _CLEARERS.append(clear)
    return clear


def clear_caches():
    """Empty every registered cache (in registration order); one failing clearer does not stop the rest."""
    errors = []
    for clear in list(_CLEARERS):
        try:
            clear()
        except Exception as exc:  # a clearer of a half-unloaded module must not block the others
            errors.append(exc)
    return errors
