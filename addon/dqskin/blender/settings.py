# SPDX-License-Identifier: GPL-3.0-or-later
"""Read the add-on's per-object settings (``Object.dqskin``), also where the add-on is not registered.

``Object.dqskin`` is defined by :mod:`dqskin.ui.properties`. A batch script (``scripts/render.py``,
the farm's bake task, regress) runs the bridge without ``dqskin.register()``: the values a user chose
and saved (the Blend Group above all) are then still in the file, but not as attributes. Blender keeps
them as ID properties: among the object's own ones in 4.x (``obj["dqskin"]``), apart from the custom
properties from 5.0 (``obj.bl_system_properties_get()["dqskin"]``). :func:`value` reads either way;
a value never set was never stored and reads as the property's default, as registered it would.

Enums are stored as their item's index: :data:`METHOD_IDS` is the order of ``Object.dqskin.method``'s
items (``dqskin.ui.preferences.METHOD_ITEMS`` is built in that order; a test ties the two).
"""

__all__ = ["METHOD_IDS", "value"]

#: ``Object.dqskin.method``'s enum identifiers, in their stored order.
METHOD_IDS = ("LBS", "DQS", "BLEND", "COR")

_ENUMS = {"method": METHOD_IDS}


def value(obj, key, default):
    """``Object.dqskin.<key>`` of ``obj``: the registered property where it exists, else the stored
    value (or ``default`` when none is stored or it is not of the default's type)."""
    settings = getattr(obj, "dqskin", None)
    if settings is not None:
        return getattr(settings, key, default)
    stored = _stored(obj)
    try:
        if stored is None or key not in stored:
            return default
        raw = stored[key]
    except (TypeError, KeyError):
        return default
    if key in _ENUMS:
        items = _ENUMS[key]
        return items[raw] if isinstance(raw, int) and 0 <= raw < len(items) else default
    if isinstance(default, bool):
        return bool(raw) if isinstance(raw, int) else default
    if isinstance(default, float):
        return float(raw) if isinstance(raw, (int, float)) and not isinstance(raw, bool) else default
    return raw if isinstance(raw, type(default)) else default


def _stored(obj):
    """The stored ``dqskin`` ID property group of ``obj``, or None (also for a custom property of that
    name that is not a group).

    Blender 5.0 has no public accessor for an unregistered add-on's saved values: its
    ``bl_system_properties_get`` is documented as for testing and debugging. It is the one way to read
    them without registering the add-on; checked on 5.0.1. Should a later version change it, the values
    read as their defaults, which is what a script read before this module (method ``blend`` then
    asks for ``--blend-group``, and the farm refuses such a bundle with that message).
    """
    get_system = getattr(obj, "bl_system_properties_get", None)  # Blender 5.0
    try:
        holder = get_system() if get_system is not None else obj
        if holder is None or "dqskin" not in holder:
            return None
        group = holder["dqskin"]
    except (TypeError, KeyError, AttributeError, ReferenceError, RuntimeError):  # no ID properties
        return None
    return group if hasattr(group, "keys") else None
