# SPDX-License-Identifier: GPL-3.0-or-later
"""scripts/build_addon.py: the add-on zips hold the add-on and nothing of the batch-render toolkit.

The toolkit (scene set-up, camera, frame files, PNG and movie encoders) lives in scripts/batch/
and is used by scripts/render.py and scripts/regress.py only; an installed add-on never needs it.
"""
import pathlib
import zipfile

import pytest

from render_helpers import REPO, load_script

# What only batch rendering does; none of it belongs in an installed add-on.
BATCH_MARKERS = ("bpy.ops.render.render", "render_frame", "write_atomic", "DiskFullError", "FFMPEG",
                 "encode_movie", "contact_sheet", "frame_camera", "from batch", "import batch")


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    build_addon = load_script(REPO / "scripts" / "build_addon.py")
    extension, legacy, _ = build_addon.build(tmp_path_factory.mktemp("dist"))
    return {"extension": (extension, ""), "legacy": (legacy, "dqskin/")}


@pytest.mark.parametrize("kind", ["extension", "legacy"])
def test_zips_hold_no_batch_render_code(zips, kind):
    path, prefix = zips[kind]
    with zipfile.ZipFile(path) as zf:
        sources = {name[len(prefix):]: zf.read(name).decode("utf-8")
                   for name in zf.namelist() if name.endswith(".py")}
    package = REPO / "addon" / "dqskin"
    shipped = {p.relative_to(package).as_posix() for p in package.rglob("*.py") if "__pycache__" not in p.parts}
    # The zip's modules are exactly the add-on package's: no script, no batch/ folder, no render.py.
    assert set(sources) == shipped, set(sources) ^ shipped
    assert "blender/compare.py" in sources and "core/framing.py" in sources
    assert not [name for name in sources if pathlib.PurePosixPath(name).name == "render.py"
                or name.startswith("batch/")]
    for name, text in sources.items():
        found = [marker for marker in BATCH_MARKERS if marker in text]
        assert not found, f"{name} holds batch-render code: {found}"
