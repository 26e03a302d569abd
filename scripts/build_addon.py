#!/usr/bin/env python3
# SPDX-License-Identifier: GPL-3.0-or-later
"""Build the two installable zips of the add-on into ``dist/``.

- ``dist/dqskin-<version>.zip``: a Blender extension (Blender 4.2+), made by Blender's own
  extension builder (``blender --command extension build``, run here through the bpy
  module) and checked with its ``validate``. ``__init__.py`` sits at the top of the zip.
- ``dist/dqskin-<version>-legacy.zip``: the same files inside a ``dqskin/`` folder, for
  Preferences > Add-ons > Install (Blender 3.4 to 4.1, or "Install from Disk" as a legacy
  add-on later). The legacy installer refuses a zip with ``__init__.py`` at the top.

Both are made from a staged copy of ``addon/dqskin`` plus the sample rigs (``sample_rigs/*.toml``,
the files they name, such as the glTF character, and the README crediting them), copied to
``<package>/sample_rigs/``, where ``dqskin.blender.sample_rigs`` looks first. Staged
files get a fixed timestamp and mode, so building twice gives byte-identical zips.

Usage::

    .venv/bin/python scripts/build_addon.py [--dist DIR] [--keep-stage]

Exit status 0 on success, 1 with a message on stderr when anything is wrong.
"""
import argparse
import ast
import io
import os
import pathlib
import shutil
import sys
import tempfile
import time
import tomllib
import zipfile

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGE_DIR = REPO / "addon" / "dqskin"
SAMPLE_RIGS_DIR = REPO / "sample_rigs"
MANIFEST = "blender_manifest.toml"

# Zip timestamps cannot be earlier than 1980; any fixed time will do.
FIXED_MTIME = 315532800 + 86400  # 1980-01-02 00:00:00 UTC
FIXED_DATE_TIME = (1980, 1, 2, 0, 0, 0)

# Never staged (the manifest's [build] paths_exclude_pattern repeats these for the builder).
STAGE_IGNORE = shutil.ignore_patterns(
    "__pycache__", "*.pyc", ".*", "*.egg-info", "*.zip", "*.blend1", "*.pc2", "dqskin_cache",
)


class BuildError(Exception):
    """A problem with the sources or the build, with a message saying what to fix."""


def read_versions(package_dir):
    """(manifest version, bl_info version string, __version__) of the package sources."""
    manifest_path = package_dir / MANIFEST
    try:
        manifest = tomllib.loads(manifest_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BuildError("{}: missing; the extension needs a manifest".format(manifest_path))
    except tomllib.TOMLDecodeError as ex:
        raise BuildError("{}: not valid TOML: {}".format(manifest_path, ex))

    init_path = package_dir / "__init__.py"
    tree = ast.parse(init_path.read_text(encoding="utf-8"), filename=str(init_path))
    bl_info = dunder_version = None
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            name = getattr(node.targets[0], "id", None)
            if name == "bl_info":
                bl_info = ast.literal_eval(node.value)
            elif name == "__version__":
                dunder_version = ast.literal_eval(node.value)
    if bl_info is None:
        raise BuildError("{}: no bl_info; the legacy install needs it".format(init_path))
    bl_info_version = ".".join(str(part) for part in bl_info.get("version", ()))
    return manifest.get("version"), bl_info_version, dunder_version


def check_version(package_dir):
    """The package version, after checking manifest, bl_info and __version__ agree."""
    manifest_version, bl_info_version, dunder_version = read_versions(package_dir)
    if not (manifest_version == bl_info_version == dunder_version):
        raise BuildError(
            "version mismatch: {} says {!r}, bl_info says {!r}, __version__ says {!r}; "
            "make them equal".format(MANIFEST, manifest_version, bl_info_version, dunder_version)
        )
    return manifest_version


def sample_rig_files(sample_rigs_dir):
    """The sample rig files the add-on needs: every ``*.toml`` definition, the files they
    name in ``[mesh] file`` (the glTF character), and the README that credits their authors.
    """
    if not sample_rigs_dir.is_dir():
        return []
    definitions = sorted(sample_rigs_dir.glob("*.toml"))
    files = set(definitions)
    for definition in definitions:
        try:
            data = tomllib.loads(definition.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as ex:
            raise BuildError("{}: not valid TOML: {}".format(definition, ex))
        referenced = data.get("mesh", {}).get("file")
        if referenced:
            path = (sample_rigs_dir / referenced).resolve()
            if path.parent != sample_rigs_dir.resolve() or not path.is_file():
                raise BuildError("{}: [mesh] file {!r} must be a file next to it in {}".format(
                    definition, referenced, sample_rigs_dir))
            files.add(path)
    readme = sample_rigs_dir / "README.md"
    if definitions and readme.is_file():
        files.add(readme)
    return sorted(files, key=lambda p: p.name)


def stage(package_dir, sample_rigs_dir, stage_root):
    """Copy the package and the sample rig definitions to ``stage_root/dqskin``.

    Returns the staged package folder. Files are copied in sorted order with a fixed
    modification time and mode, so that the builders see the same input every time.
    """
    staged = stage_root / "dqskin"
    shutil.copytree(package_dir, staged, ignore=STAGE_IGNORE)
    rig_files = sample_rig_files(sample_rigs_dir)
    if rig_files:
        rigs_dest = staged / "sample_rigs"
        rigs_dest.mkdir(exist_ok=True)
        for rig_file in rig_files:
            shutil.copyfile(rig_file, rigs_dest / rig_file.name)
    else:
        print("warning: no sample rig definitions in {}; \"Add sample rig\" will not find any "
              "in the installed add-on".format(sample_rigs_dir), file=sys.stderr)

    for path in sorted(staged.rglob("*"), reverse=True):
        os.chmod(path, 0o755 if path.is_dir() else 0o644)
        os.utime(path, (FIXED_MTIME, FIXED_MTIME))
    os.utime(staged, (FIXED_MTIME, FIXED_MTIME))
    return staged


def run_extension_cli(args):
    """Run ``blender --command extension <args>`` through the bpy module; return (code, output)."""
    try:
        import bpy  # noqa: F401  (puts Blender's bundled add-ons, bl_pkg among them, on sys.path)
        from bl_pkg import bl_extension_cli
    except ImportError as ex:
        raise BuildError("Blender's extension builder needs the bpy module ({}); "
                         "run this with .venv/bin/python (make addon)".format(ex))
    out = io.StringIO()
    stdout = sys.stdout
    sys.stdout = out
    try:
        code = bl_extension_cli.cli_extension_handler(list(args))
    except SystemExit as ex:  # argparse errors exit
        code = ex.code if isinstance(ex.code, int) else 1
    finally:
        sys.stdout = stdout
    return code, out.getvalue().strip()


def build_extension(staged, output_path):
    """Build the extension zip with Blender's builder, then validate it. Returns validator output.

    The builder stamps entries with the files' local modification time, so it runs with
    ``TZ=UTC``: the fixed staged timestamps then give the same bytes on every machine.
    (Entry order is the file system's directory order, stable for a given file system.)
    """
    tz = os.environ.get("TZ")
    os.environ["TZ"] = "UTC"
    time.tzset()
    try:
        code, text = run_extension_cli(
            ["build", "--source-dir", str(staged), "--output-filepath", str(output_path)])
    finally:
        if tz is None:
            del os.environ["TZ"]
        else:
            os.environ["TZ"] = tz
        time.tzset()
    if code != 0 or not output_path.is_file():
        raise BuildError("Blender's extension build failed (exit {}):\n{}".format(code, text))
    code, text = run_extension_cli(["validate", str(output_path)])
    if code != 0:
        raise BuildError("Blender's validator rejected {} (exit {}):\n{}".format(output_path, code, text))
    return text


def build_legacy(extension_zip, output_path, folder="dqskin"):
    """Write the legacy zip: the extension zip's files under ``folder/``, deterministically.

    Taking the file list from the extension zip means both zips hold exactly the same files
    (the manifest's exclude patterns apply to both). Entries are sorted, with fixed
    timestamps and modes.
    """
    with zipfile.ZipFile(extension_zip) as source:
        entries = sorted((info.filename, source.read(info)) for info in source.infolist()
                         if not info.is_dir())
    tmp_path = output_path.with_name("." + output_path.name)
    with zipfile.ZipFile(tmp_path, "w") as zf:
        for name, data in entries:
            info = zipfile.ZipInfo(folder + "/" + name, date_time=FIXED_DATE_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o100644 << 16)
            info.create_system = 3  # Unix, so the mode above is honoured
            zf.writestr(info, data, compresslevel=9)
    os.replace(tmp_path, output_path)
    return len(entries)


def build(dist_dir, keep_stage=False, package_dir=None, sample_rigs_dir=None):
    """Build both zips into ``dist_dir``; returns (extension zip, legacy zip, validator output).

    ``package_dir`` and ``sample_rigs_dir`` default to the checkout's ``addon/dqskin`` and
    ``sample_rigs``.
    """
    package_dir = PACKAGE_DIR if package_dir is None else pathlib.Path(package_dir)
    sample_rigs_dir = SAMPLE_RIGS_DIR if sample_rigs_dir is None else pathlib.Path(sample_rigs_dir)
    version = check_version(package_dir)
    dist_dir.mkdir(parents=True, exist_ok=True)
    extension_zip = dist_dir / "dqskin-{}.zip".format(version)
    legacy_zip = dist_dir / "dqskin-{}-legacy.zip".format(version)

    stage_root = pathlib.Path(tempfile.mkdtemp(prefix="dqskin-stage-"))
    try:
        staged = stage(package_dir, sample_rigs_dir, stage_root)
        if extension_zip.exists():
            extension_zip.unlink()
        validation = build_extension(staged, extension_zip)
        build_legacy(extension_zip, legacy_zip)
    finally:
        if keep_stage:
            print("staged package kept in {}".format(stage_root))
        else:
            shutil.rmtree(stage_root, ignore_errors=True)
    return extension_zip, legacy_zip, validation


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dist", type=pathlib.Path, default=REPO / "dist",
                        help="output folder (default: dist/ at the repository top)")
    parser.add_argument("--keep-stage", action="store_true",
                        help="keep the staged package folder and print where it is")
    args = parser.parse_args(argv)
    try:
        extension_zip, legacy_zip, validation = build(args.dist.resolve(), args.keep_stage)
    except BuildError as ex:
        print("build_addon: error: {}".format(ex), file=sys.stderr)
        return 1
    for path in (extension_zip, legacy_zip):
        with zipfile.ZipFile(path) as zf:
            count = sum(1 for info in zf.infolist() if not info.is_dir())
        print("wrote {} ({} files, {} bytes)".format(path, count, path.stat().st_size))
    print("validator: {}".format(validation.replace("\n", " | ")))
    return 0


if __name__ == "__main__":
    import _exit  # scripts/_exit.py: the script's own exit status under every Blender version
    _exit.run(main)
