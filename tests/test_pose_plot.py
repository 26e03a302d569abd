"""scripts/plot_paths.py runs on the seed rig and reports Blender's and the screw's halfway points."""
import importlib.util
import pathlib


SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "plot_paths.py"


def test_plot_paths_seed_png(bpy, tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("plot_paths", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    output = module.main(["--output", str(tmp_path / "seed.png"), "--samples", "2"])
    data = output.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000
    out = capsys.readouterr().out
    assert "frame 6: Blender [0.0, 0.0, 0.0]  screw [0.0, 2.0, 0.0]" in out.replace("-0.0", "0.0")
