"""Build and validate the PoI extension zips with Blender's own extension CLI.

Usage: python scripts/build_extension.py [--output-dir dist] [--no-wheels]

The repository root is the extension (blender_manifest.toml and __init__.py); the manifest's
``[build] paths_exclude_pattern`` keeps .venv, tests and benchmarks out of the zip.

Packages the add-on imports inside Blender's process come with the zip as wheels (Blender's
extension convention): pycolmap (COLMAP import/export); numpy is bundled by Blender 4.2+. Torch,
OpenEXR, OpenCV and the rest are used only by the job Python (the .venv of scripts/setup_env.sh).
The wheels are downloaded once into ``wheels/`` (git-ignored) with ``pip download --only-binary``
for Linux x86_64, Windows x64 and macOS arm64, Python 3.11 (Blender 4.2-5.0) and 3.13 (5.1+),
where PyPI has them. The committed manifest lists no wheels: the build runs on a staged copy of
the tree whose manifest gets ``platforms`` and ``wheels``, and ``blender_ext.py build
--split-platforms`` writes one zip per platform with only that platform's wheels.
Prints the zips' paths, this machine's first.
"""
from __future__ import annotations

import argparse
import importlib.util
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WHEELS_DIR = ROOT / "wheels"
# Blender-side packages shipped as wheels (version pinned in requirements.txt).
WHEEL_PACKAGES = ("pycolmap",)
PYTHON_VERSIONS = ("3.11", "3.13")  # Blender 4.2-5.0, Blender 5.1+
# Blender platform -> pip --platform tags (pip takes several; each means "this or older").
PLATFORM_TAGS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx_15_0_arm64", "macosx_14_0_arm64", "macosx_11_0_arm64"),
}
# Top-level entries never copied into the staging tree (the manifest's excludes apply as well).
_STAGE_SKIP = {".git", ".venv", ".venv-bpy52", ".venv-bpy53", ".ci", ".pytest_cache", "tests", "benchmarks", "build", "dist",
               "wheels", "workspace", "poi_demo", "bench_workspaces", "__pycache__"}


def blender_ext_cli() -> Path:
    """blender_ext.py of the installed bpy module (``bpy/<version>/scripts/addons_core/bl_pkg/cli``)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        raise SystemExit("the bpy module is not installed: pip install bpy (see requirements.txt)")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit(f"blender_ext.py not found under {Path(spec.origin).parent}")
    return found[-1]


def _run(args: list[str]) -> str:
    proc = subprocess.run([sys.executable, str(blender_ext_cli()), *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"blender_ext {args[0]} failed ({proc.returncode}):\n{proc.stdout}{proc.stderr}")
    return proc.stdout


def this_platform() -> str:
    """This machine as a Blender platform name (``linux-x64``, ``windows-x64``, ``macos-arm64``)."""
    system = {"darwin": "macos", "win32": "windows"}.get(sys.platform, sys.platform)
    machine = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64"}.get(platform.machine().lower(),
                                                                       platform.machine().lower())
    return f"{system}-{machine}"


def pinned_versions(requirements=ROOT / "requirements.txt") -> dict:
    pins = {}
    for line in Path(requirements).read_text().splitlines():
        m = re.match(r"^\s*([A-Za-z0-9_.-]+)\s*==\s*([^\s;#]+)", line)
        if m:
            pins[m.group(1).lower()] = m.group(2)
    return pins


def _wheel_matches(name: str, package: str, version: str, py: str, blender_platform: str) -> bool:
    parts = name[:-4].split("-")
    if len(parts) < 5 or parts[0].lower().replace("_", "-") != package.replace("_", "-") or parts[1] != version:
        return False
    tag = "cp" + py.replace(".", "")
    plat = parts[-1]
    arch = blender_platform.split("-")[1]
    if blender_platform.startswith("linux"):
        plat_ok = "linux" in plat and (plat.endswith("x86_64") if arch == "x64" else plat.endswith("aarch64"))
    elif blender_platform.startswith("windows"):
        plat_ok = plat == "win_amd64"
    else:
        plat_ok = plat.startswith("macosx") and (plat.endswith("arm64") or plat.endswith("universal2"))
    return parts[-3] in (tag, "py3") and plat_ok


def download_wheels(wheels_dir=WHEELS_DIR, packages=WHEEL_PACKAGES, platforms=tuple(PLATFORM_TAGS),
                    python_versions=PYTHON_VERSIONS, log=print) -> list[Path]:
    """The wheels of ``packages`` (pinned versions) for every platform and Python where PyPI has
    them, downloaded into ``wheels_dir`` unless already there. Returns their paths."""
    wheels_dir = Path(wheels_dir)
    wheels_dir.mkdir(parents=True, exist_ok=True)
    pins = pinned_versions()
    found = []
    for package in packages:
        version = pins.get(package)
        if version is None:
            raise SystemExit(f"{package} is not pinned in requirements.txt")
        for blender_platform in platforms:
            for py in python_versions:
                have = [p for p in sorted(wheels_dir.glob("*.whl")) if _wheel_matches(p.name, package, version, py,
                                                                                    blender_platform)]
                if not have:
                    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
                           "--no-deps", "--only-binary=:all:", "--python-version", py, "--implementation", "cp",
                           "--dest", str(wheels_dir), f"{package}=={version}"]
                    for tag in PLATFORM_TAGS[blender_platform]:
                        cmd += ["--platform", tag]
                    proc = subprocess.run(cmd, capture_output=True, text=True)
                    have = [p for p in sorted(wheels_dir.glob("*.whl"))
                            if _wheel_matches(p.name, package, version, py, blender_platform)]
                    if not have:
                        log(f"note: no {package} {version} wheel for {blender_platform}, Python {py} "
                            f"({(proc.stderr.strip().splitlines() or ['pip found none'])[-1]})")
                found += have[:1]
    return found


def _stage(source_dir: Path, stage: Path, wheels: list[Path]) -> None:
    """Copy the extension's files into ``stage`` and give its manifest the wheels and platforms."""
    def ignore(folder, names):
        return [n for n in names if n in ("__pycache__", ".pytest_cache") or n.endswith(".pyc")
                or (Path(folder) == source_dir and n in _STAGE_SKIP)]

    shutil.copytree(source_dir, stage, ignore=ignore, symlinks=False)
    if not wheels:
        return
    (stage / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, stage / "wheels" / w.name)
    platforms = sorted({p for p in PLATFORM_TAGS for w in wheels
                        if any(_wheel_matches(w.name, w.name.split("-")[0], w.name.split("-")[1], py, p)
                               for py in PYTHON_VERSIONS)})
    text = (stage / "blender_manifest.toml").read_text()
    lines = ["platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]",
             "wheels = [", *[f'  "./wheels/{w.name}",' for w in wheels], "]", ""]
    first_table = re.search(r"^\[", text, re.M)  # top-level keys go before the first [table]
    at = first_table.start() if first_table else len(text)
    (stage / "blender_manifest.toml").write_text(text[:at] + "\n".join(lines) + "\n" + text[at:])


def build_extension_zips(output_dir, source_dir=ROOT, *, wheels: bool = True, log=print) -> dict:
    """Build one validated zip per platform into ``output_dir``: {blender platform: zip path}.
    Without wheels (or none downloadable) one platform-independent zip: {"any": path}."""
    output_dir = Path(output_dir).resolve()
    output_dir.mkdir(parents=True, exist_ok=True)
    source_dir = Path(source_dir).resolve()
    manifest = (source_dir / "blender_manifest.toml").read_text()
    ext_id = _manifest_value(manifest, "id")
    version = _manifest_value(manifest, "version")
    found = download_wheels(log=log) if wheels else []
    with tempfile.TemporaryDirectory(prefix="poi_ext_") as tmp:
        stage = Path(tmp) / ext_id
        _stage(source_dir, stage, found)
        if not found:
            zip_path = output_dir / f"{ext_id}-{version}.zip"
            _run(["build", "--source-dir", str(stage), "--output-filepath", str(zip_path)])
            _run(["validate", str(zip_path)])
            return {"any": zip_path}
        before = set(output_dir.glob("*.zip"))
        _run(["build", "--source-dir", str(stage), "--output-dir", str(output_dir), "--split-platforms"])
        zips = {}
        for z in sorted(set(output_dir.glob(f"{ext_id}-{version}-*.zip")) | (set(output_dir.glob("*.zip")) - before)):
            _run(["validate", str(z)])
            zips[z.stem.rsplit("-", 1)[-1].replace("_", "-")] = z
        return zips


def build_extension(output_dir, source_dir=ROOT, *, wheels: bool = True) -> Path:
    """Build the zips (see :func:`build_extension_zips`) and return the one for this machine."""
    zips = build_extension_zips(output_dir, source_dir, wheels=wheels)
    return zips.get(this_platform()) or zips.get("any") or next(iter(zips.values()))


def _manifest_value(text: str, key: str) -> str:
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        import re

        return re.search(rf'^{key}\s*=\s*"([^"]+)"', text, re.M).group(1)
    return str(tomllib.loads(text)[key])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", default=str(ROOT / "dist"))
    parser.add_argument("--no-wheels", action="store_true",
                        help="one zip without bundled wheels (pycolmap must then be installed by hand)")
    args = parser.parse_args(argv)
    zips = build_extension_zips(args.output_dir, wheels=not args.no_wheels)
    here = this_platform()
    for name in sorted(zips, key=lambda n: n != here):
        print(zips[name])
    return 0


if __name__ == "__main__":
    sys.exit(main())
