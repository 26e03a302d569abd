# SPDX-License-Identifier: GPL-3.0-or-later
"""One validation layer for every number or path a user types: CLI options, TOML fields and
operator properties. Standard library + numpy only (no bpy): the add-on, the bridge and the
scripts share it, so two scripts never disagree on one option.

Every check returns the clean value or raises :class:`dqskin.errors.DqskinError` (a ValueError)
with one line ``"<where>: <value> ...; allowed: <range>"``, where ``where`` names the file and
field (``"rig.toml: frame_start"``) or the option (``"--fps"``).

The named bounds (:data:`BOUNDS`) are the one place the allowed range of a shared option lives:
``check("fps", value, "--fps")`` refuses what ``render.py`` and ``regress.py`` both must refuse.
"""
import difflib
import math
import os

import numpy as np

from .errors import DqskinError

__all__ = ("BOUNDS", "number", "integer", "vector", "check", "resolution", "output_file", "finite_array",
           "keys", "string", "relative_name", "choice", "strings", "tables", "toml_file", "output_folder")

#: name -> (kind, low, high): the allowed range of a shared option, both ends included.
#: Upper bounds are sane, not physical: a frame number Blender accepts (its MAXFRAME is 1 048 574),
#: a mesh a sample rig can build in memory, an image a render farm writes.
BOUNDS = {
    "frame": ("int", 0, 1_048_574),
    "fps": ("float", 0.1, 1000.0),
    "samples": ("int", 1, 65_536),
    "seed": ("int", 0, 2**31 - 1),
    "resolution": ("int", 8, 8192),           # pixels, each of width and height
    "threshold": ("float", 0.0, 1.0),          # a fraction (image difference, tolerance ratios)
    "percent": ("float", 0.0, 100.0),
    "tolerance": ("float", 0.0, 1e6),
    "rings": ("int", 2, 4096),                 # sample-rig cylinder rings
    "segments": ("int", 3, 4096),              # sample-rig cylinder segments
    "stripes": ("int", 0, 4096),
    "coordinate": ("float", -1e6, 1e6),        # metres: a rig's heads, tails, locations, radii
    "radius": ("float", 1e-6, 1e6),
    "scale": ("float", -1e6, 1e6),
    "angle": ("float", -1e6, 1e6),             # degrees
    "vertices": ("int", 1, 20_000_000),        # the most vertices a generated mesh may have
}


def _fail(where, text):
    raise DqskinError(f"{where}: {text}")


def _range_text(low, high):
    return f"{low:g}..{high:g}" if isinstance(low, float) or isinstance(high, float) else f"{low}..{high}"


def number(value, where, low=None, high=None):
    """A finite float in ``low..high`` (either may be None) from an int/float/numeric string."""
    if isinstance(value, bool):
        _fail(where, f"expected a number, got {value!r}")
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            _fail(where, f"expected a number, got {value!r}")
    elif not isinstance(value, (int, float, np.integer, np.floating)):
        _fail(where, f"expected a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:
        _fail(where, f"{value} is too large; allowed: {_range_text(low, high)}")
    if not math.isfinite(value):
        _fail(where, f"must be a finite number, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        _fail(where, f"{value:g} is out of range; allowed: {lo}..{hi}")
    return value


def integer(value, where, low=None, high=None):
    """An int in ``low..high`` from an int, an integral float (5.0) or a numeric string."""
    if isinstance(value, bool):
        _fail(where, f"expected an integer, got {value!r}")
    if isinstance(value, str):
        text = value.strip()
        try:
            value = int(text)
        except ValueError:
            try:
                value = float(text)
            except ValueError:
                _fail(where, f"expected an integer, got {value!r}")
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            _fail(where, f"must be a finite integer, got {value!r}")
        if not float(value).is_integer():
            _fail(where, f"expected an integer, got {value!r}")
        if abs(value) > 2**62:
            _fail(where, f"{value:g} is out of range; allowed: {_range_text(low, high)}")
        value = int(value)
    elif isinstance(value, (int, np.integer)):
        value = int(value)
    else:
        _fail(where, f"expected an integer, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else str(low)
        hi = "inf" if high is None else str(high)
        _fail(where, f"{value} is out of range; allowed: {lo}..{hi}")
    return value


def check(name, value, where):
    """``value`` checked against the named bound of :data:`BOUNDS` (``"fps"``, ``"frame"``, ...)."""
    kind, low, high = BOUNDS[name]
    return (integer if kind == "int" else number)(value, where, low, high)


def vector(value, length, where, bound="coordinate"):
    """A list of ``length`` finite floats within the named bound."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != length:
        _fail(where, f"expected a list of {length} numbers, got {value!r}")
    return [check(bound, x, f"{where}[{i}]") for i, x in enumerate(value)]


def resolution(spec, where="--resolution"):
    """``"WxH"`` (or a 2-sequence) -> (width, height), each in the ``resolution`` bound."""
    if isinstance(spec, str):
        parts = spec.lower().split("x")
        if len(parts) != 2:
            _fail(where, f"'{spec}' is not of the form WxH, e.g. 320x240")
    elif isinstance(spec, (list, tuple)) and len(spec) == 2:
        parts = list(spec)
    else:
        _fail(where, f"{spec!r} is not of the form WxH (a string \"320x240\" or [320, 240])")
    _, low, high = BOUNDS["resolution"]
    try:
        return tuple(integer(p, where, low, high) for p in parts)
    except DqskinError:
        _fail(where, f"{spec!r}: width and height must be whole numbers in {low}..{high} pixels")


def _why_not_writable(folder):
    """'a read-only file system' (a mounted disc, a read-only share) or 'permission denied'."""
    try:
        if os.statvfs(folder).f_flag & getattr(os, "ST_RDONLY", 1):
            return "a read-only file system"
    except (OSError, AttributeError):          # no statvfs (Windows)
        pass
    return "permission denied"


def output_file(path, where, extension=None):
    """An absolute file path that can be written, checked before any work.

    Refuses an empty path, an existing folder of that name, a missing ``extension`` (given with
    its dot, e.g. ``".pc2"``: the path must end with it; callers that add it do so first), a
    parent that is a file, and a parent folder (or its nearest existing ancestor, when the
    folders would be made) that is not writable. Returns the absolute path.
    """
    if not path or not str(path).strip():
        _fail(where, "no file path given; give one")
    path = os.path.abspath(os.fspath(path))
    if extension and not path.lower().endswith(extension.lower()):
        _fail(where, f"'{path}' does not end with {extension}; give a {extension} file")
    if os.path.isdir(path):
        _fail(where, f"'{path}' is a folder; give a file name inside it (e.g. {os.path.join(path, 'cache')}"
                     f"{extension or ''})")
    if os.path.basename(path) in ("", extension):
        _fail(where, f"'{path}' has no file name; give one")
    folder = os.path.dirname(path)
    existing = folder
    while existing and not os.path.exists(existing):
        parent = os.path.dirname(existing)
        if parent == existing:
            break
        existing = parent
    if existing and not os.path.isdir(existing):
        _fail(where, f"'{existing}' is a file, not a folder; choose another folder for '{os.path.basename(path)}'")
    if existing and not os.access(existing, os.W_OK | os.X_OK):
        _fail(where, f"cannot write in '{existing}' ({_why_not_writable(existing)}); choose another folder")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        _fail(where, f"'{path}' exists and is read-only; choose another file or make it writable")
    return path


def output_folder(path, where):
    """An absolute folder path that exists or can be made, and can be written, checked before any work.

    Refuses an empty path, an existing file of that name, a file among the folders to be made,
    and a folder (or its nearest existing ancestor) that is not writable. Makes nothing.
    """
    if path is None or not str(path).strip():
        _fail(where, "no folder given; give one")
    path = os.path.abspath(os.fspath(path))
    existing = path
    while not os.path.exists(existing):
        parent = os.path.dirname(existing)
        if parent == existing:
            break
        existing = parent
    if not os.path.isdir(existing):
        if existing == path:
            _fail(where, f"'{path}' is a file, not a folder; give a folder")
        _fail(where, f"'{existing}' is a file, so the folder '{path}' cannot be made; choose another folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        _fail(where, f"cannot write in '{existing}' ({_why_not_writable(existing)}); choose another folder")
    return path


def finite_array(values, what, item="vertex"):
    """Raise naming ``what`` and the first non-finite ``item`` (row) of ``values``, else return it.

    ``values`` is an (N, ...) array about to be written into Blender data or a file; the check
    is on the result itself (finite inputs can overflow).
    """
    values = np.asarray(values)
    finite = np.isfinite(values)
    if finite.all():
        return values
    rows = finite.reshape(len(values), -1).all(axis=1) if values.ndim > 1 else finite
    first = int(np.flatnonzero(~rows)[0])
    count = int((~rows).sum())
    plural = {"vertex": "vertices"}.get(item, item + "s")
    _fail(what, f"the result is not finite at {item} {first} ({values[first].tolist()}), "
                f"{count} {item if count == 1 else plural} in all; nothing was written. Check the mesh "
                "and the pose for NaN, infinite or huge values (e.g. a huge bone scale)")


# --- TOML tables: keys, strings, choices, lists of tables -----------------------------------------

def _kind(value):
    """What a TOML value is, in the user's words (for "expected a string, got a list ...")."""
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, (int, float)):
        return f"a number ({value!r})"
    if isinstance(value, str):
        return f"a string ({value!r})"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, (list, tuple)):
        return f"a list ({list(value)!r})" if len(repr(value)) < 80 else f"a list of {len(value)} items"
    return type(value).__name__


def keys(table, allowed, where):
    """Refuse a key of ``table`` that is not in ``allowed``, suggesting the nearest (a typo)."""
    unknown = sorted(set(table) - set(allowed))
    if not unknown:
        return table
    key = unknown[0]
    near = difflib.get_close_matches(key, sorted(allowed), n=1, cutoff=0.6)
    hint = f"did you mean '{near[0]}'? " if near else ""
    more = f" (and {', '.join(unknown[1:])})" if len(unknown) > 1 else ""
    _fail(where, f"unknown key '{key}'{more}; {hint}allowed: {', '.join(sorted(allowed))}")


def string(value, where):
    """A non-empty string (TOML ``"..."``)."""
    if not isinstance(value, str):
        _fail(where, f"expected a string, got {_kind(value)}")
    if not value.strip():
        _fail(where, "is empty; give a name")
    return value


def relative_name(value, where):
    """A non-empty string that names a file below a folder: ``/`` may group names into subfolders,
    but no part may be empty, ``.`` or ``..``, and no ``\\`` or NUL (it must not reach outside the folder)."""
    string(value, where)
    parts = value.split("/")
    if any(c in value for c in "\\:\0") or any(part.strip() in ("", ".", "..") for part in parts):
        _fail(where, f"'{value}' is not a name below a folder: '/' may separate non-empty parts, but no part "
                     "may be '.' or '..', and no '\\' or ':' (a Windows drive)")
    return value


def choice(value, where, choices):
    """One of ``choices`` (strings)."""
    if not isinstance(value, str):
        _fail(where, f"expected one of {', '.join(choices)} (a string), got {_kind(value)}")
    if value not in choices:
        near = [c for c in choices if c.lower() == value.strip().lower()] or \
            difflib.get_close_matches(value, list(choices), n=1, cutoff=0.6)
        hint = f"did you mean '{near[0]}'? " if near else ""
        _fail(where, f"'{value}' is not known; {hint}allowed: {', '.join(choices)}")
    return value


def strings(value, where):
    """A non-empty list of non-empty strings (``["Body", "Head"]``)."""
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        _fail(where, f"expected a list of names (e.g. [\"Body\"]), got {_kind(value)}")
    if not value:
        _fail(where, "is an empty list; give at least one name or leave the key out")
    for i, item in enumerate(value):
        if not isinstance(item, str) or not item.strip():
            _fail(where, f"item {i + 1} is {_kind(item)}; expected a non-empty string")
    return list(value)


def tables(value, where, key):
    """A list of tables: TOML ``[[key]]`` entries (not ``key = "x"``, not one ``[key]`` table)."""
    if isinstance(value, dict):
        _fail(where, f"'[{key}]' is one table; write each entry as '[[{key}]]' (two brackets)")
    if not isinstance(value, list) or not all(isinstance(item, dict) for item in value):
        _fail(where, f"'{key}' must be [[{key}]] tables, got {_kind(value)}; write each entry as "
                     f"'[[{key}]]' followed by its keys")
    return value


def toml_file(path):
    """A TOML file as a dict; a missing, unreadable, non-UTF-8 or invalid file is one line naming it
    (and the line and column of a syntax error, as ``tomllib`` reports them)."""
    import tomllib

    try:
        with open(path, "rb") as stream:
            return tomllib.load(stream)
    except FileNotFoundError:
        _fail(path, "no such file")
    except IsADirectoryError:
        _fail(path, "is a folder, not a TOML file")
    except OSError as error:
        _fail(path, f"cannot be read ({error.strerror or error})")
    except UnicodeDecodeError as error:
        _fail(path, f"not valid TOML: not UTF-8 text (byte {error.start})")
    except tomllib.TOMLDecodeError as error:
        _fail(path, f"not valid TOML ({error})")
