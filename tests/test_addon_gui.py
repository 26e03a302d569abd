# SPDX-License-Identifier: GPL-3.0-or-later
"""The add-on in a real Blender window: ``scripts/gui_screenshot.py`` under Xvfb.

Runs only where Debian's ``blender`` and ``Xvfb`` are on the PATH
(``apt-get install -y blender xvfb python3-numpy``); skipped with that reason elsewhere.
Takes about 20 s.
"""
import json
import pathlib
import shutil
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "gui_screenshot.py"

pytestmark = pytest.mark.skipif(
    not (shutil.which("blender") and shutil.which("Xvfb")),
    reason="needs Blender and Xvfb on PATH (apt-get install -y blender xvfb python3-numpy)",
)


def _events(stdout):
    return [json.loads(line[len("blender: "):]) for line in stdout.splitlines()
            if line.startswith("blender: {")]


def _not_blank(path):
    """(distinct colours, brightness range) of a PNG, from the decoded pixels."""
    from PIL import Image

    with Image.open(path) as image:
        rgb = image.convert("RGB")
        colours = len(rgb.getcolors(maxcolors=1 << 20) or ())
        low, high = min(e[0] for e in rgb.getextrema()), max(e[1] for e in rgb.getextrema())
    return colours, high - low


def test_gui_screenshot_shows_the_dq_skin_tab(tmp_path):
    output = tmp_path / "dqskin_gui.png"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--output", str(output)],
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    events = {event["event"]: event for event in _events(proc.stdout)}
    assert events["installed"]["result"] == ["FINISHED"]
    registered = events["registered"]
    assert registered["module"] == "dqskin"
    # Loaded from the isolated user folder the script made, not from the checkout.
    assert registered["file"].endswith("/user/scripts/addons/dqskin/__init__.py"), registered["file"]
    assert "DQSKIN_AP_preferences" in registered["classes"]
    assert "VIEW3D_PT_dqskin" in registered["classes"]
    assert events["tab_active"]
    assert events["screenshot"]["tab_active"] is True
    assert "error" not in events and "enable_failed" not in events

    log = output.with_suffix(".log").read_text()
    assert "Traceback" not in log, log[-3000:]

    assert output.is_file()
    colours, spread = _not_blank(output)
    assert colours > 500 and spread > 100, (colours, spread)
    sidebar = output.with_name("dqskin_gui_sidebar.png")
    assert sidebar.is_file()
    colours, spread = _not_blank(sidebar)
    assert colours > 20 and spread > 100, (colours, spread)
    # The add-on preferences, drawn by Blender 3.4 in its Preferences window.
    assert events["preferences_screenshot"]
    preferences = output.with_name("dqskin_gui_preferences.png")
    colours, spread = _not_blank(preferences)
    assert colours > 20 and spread > 100, (colours, spread)
