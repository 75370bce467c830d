"""The wheels the Blender extension carries: download them for each platform, check the manifest.

    python scripts/extension_wheels.py fetch [--write-manifest]   # -> wheels/ (what the manifest names)
    python scripts/extension_wheels.py check                      # the manifest's list, offline

``fetch`` runs ``pip download --only-binary=:all: --no-deps --platform ... --python-version ...``
of ``requirements/extension.txt`` once per (platform, Python) of :data:`TARGETS` into a cache
(``$NS_WHEEL_CACHE``, default ``~/.cache/neural_scenes/extension-wheels``; a target whose folder
already holds every pinned wheel is not asked again, so a rerun needs no network), then links the
wheels into ``wheels/`` at the repository root (git-ignored), where ``blender_manifest.toml``'s
``wheels = ["./wheels/...", ...]`` points. The list in the manifest must be exactly what was
fetched: otherwise it stops and names the difference (``--write-manifest`` rewrites the list,
after a pin changed). ``check`` verifies the manifest's list without the network: every wheel is a
pinned version, and each platform and Python version gets exactly one wheel of each pin.

Blender installs, of an extension's wheels, those whose platform and Python tags fit the running
Blender (``bl_pkg``'s ``_extensions_wheel_filter_for_this_system``), so one zip per platform can
carry the cp311 wheels (Blender 4.2 to 5.0) and the cp313 ones (5.1+) side by side;
``blender_ext.py build --split-platforms`` puts into each platform's zip the wheels whose
platform tag is that platform's (or ``any``).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "blender_manifest.toml"
REQUIREMENTS = ROOT / "requirements" / "extension.txt"
WHEELS_DIR = ROOT / "wheels"
#: How the manifest names a wheel: relative to the manifest's folder.
WHEEL_PREFIX = "./wheels/"


@dataclass(frozen=True)
class Target:
    """One Blender platform: the pip platform tags to ask for and the Python versions to cover."""

    pip_platforms: tuple[str, ...]
    pythons: tuple[str, ...]


#: Blender's platforms and their Pythons: 3.11 for Blender 4.2 to 5.0, 3.13 for 5.1+. Linux: glibc
#: 2.28 (what Blender 4.2+ needs itself). macOS arm64: 12.0, scipy's oldest arm64 wheel.
#: macOS x64: 3.11 only, because Blender 4.5 LTS is the last release for Intel Macs.
TARGETS: dict[str, Target] = {
    "linux-x64": Target(
        ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
        ("3.11", "3.13"),
    ),
    "windows-x64": Target(("win_amd64",), ("3.11", "3.13")),
    "macos-arm64": Target(("macosx_12_0_arm64",), ("3.11", "3.13")),
    "macos-x64": Target(("macosx_11_0_x86_64",), ("3.11",)),
}


@dataclass(frozen=True)
class WheelName:
    """The parts of a wheel file name (``name-version(-build)?-python-abi-platform.whl``)."""

    filename: str
    name: str
    version: str
    python_tag: str
    abi_tag: str
    platform_tag: str

    @classmethod
    def parse(cls, filename: str) -> WheelName:
        base = os.path.basename(filename)
        parts = base.removesuffix(".whl").split("-")
        if not base.endswith(".whl") or not 5 <= len(parts) <= 6:
            raise ValueError(f"{filename}: not a wheel file name")
        return cls(base, normalise(parts[0]), parts[1], *parts[-3:])

    def platforms(self) -> set[str]:
        """The Blender platforms this wheel installs on."""
        out: set[str] = set()
        for tag in self.platform_tag.split("."):
            if tag == "any":
                return set(TARGETS)
            if tag.startswith("manylinux") and tag.endswith("_x86_64"):
                out.add("linux-x64")
            elif tag == "win_amd64":
                out.add("windows-x64")
            elif tag.startswith("macosx_") and tag.endswith(("_arm64", "_universal2")):
                out.add("macos-arm64")
            if tag.startswith("macosx_") and tag.endswith(("_x86_64", "_universal2")):
                out.add("macos-x64")
        return out

    def fits_python(self, version: str) -> bool:
        """Whether Blender with Python ``version`` ("3.11") installs it (the rule of bl_pkg)."""
        major, minor = (int(x) for x in version.split("."))
        for tag in self.python_tag.split("."):
            m = re.fullmatch(r"(cp|py)(\d)(\d*)", tag)
            if m is None:
                continue
            tag_major, tag_minor = int(m.group(2)), int(m.group(3) or -1)
            if tag_minor < 0:
                if tag_major == major:
                    return True
            elif (tag_major, tag_minor) == (major, minor):
                return True
            elif "abi3" in self.abi_tag.split(".") and (major, minor) >= (tag_major, tag_minor):
                return True
        return False


def normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def read_pins(path: Path = REQUIREMENTS) -> dict[str, str]:
    """``{normalised name: version}`` of a requirements file of ``name==version`` lines."""
    pins: dict[str, str] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9_.-]+)==([A-Za-z0-9_.+!-]+)", line)
        if m is None:
            raise ValueError(f"{path}:{n}: expected NAME==VERSION, found {line!r}")
        pins[normalise(m.group(1))] = m.group(2)
    return pins


def check_wheel_set(
    filenames: list[str], pins: dict[str, str], targets: dict[str, Target] = TARGETS
) -> list[str]:
    """What is wrong with a set of wheels (empty if nothing): each must be a pinned version for
    some target, and each target platform and Python version gets exactly one wheel per pin."""
    errors: list[str] = []
    wheels = []
    for f in filenames:
        try:
            w = WheelName.parse(f)
        except ValueError as e:
            errors.append(str(e))
            continue
        if pins.get(w.name) != w.version:
            errors.append(f"{w.filename}: not a pinned version (pins: {pins.get(w.name)})")
        wheels.append(w)
    used: set[str] = set()
    for platform, target in targets.items():
        for py in target.pythons:
            for name in pins:
                fit = [
                    w.filename
                    for w in wheels
                    if w.name == name and platform in w.platforms() and w.fits_python(py)
                ]
                if len(fit) != 1:
                    errors.append(
                        f"{platform}, Python {py}: {name} has {len(fit)} wheels (want 1): {fit}"
                    )
                used.update(fit)
    errors += [
        f"{w.filename}: no target platform installs it" for w in wheels if w.filename not in used
    ]
    return errors


def manifest_wheels(path: Path = MANIFEST) -> list[str]:
    with open(path, "rb") as f:
        return list(tomllib.load(f).get("wheels", []))


def write_manifest_wheels(path: Path, filenames: list[str]) -> None:
    """Replace the ``wheels = [...]`` list of the manifest (one wheel a line)."""
    text = path.read_text()
    body = "".join(f'  "{WHEEL_PREFIX}{f}",\n' for f in sorted(filenames))
    new, n = re.subn(r"(?ms)^wheels = \[\n.*?^\]\n", f"wheels = [\n{body}]\n", text)
    if n != 1:
        raise SystemExit(f"{path}: no 'wheels = [' ... ']' block (one entry a line) to rewrite")
    path.write_text(new)


def _complete(folder: Path, pins: dict[str, str]) -> list[str] | None:
    """The wheels in ``folder`` if it holds exactly one of each pin, else None."""
    if not folder.is_dir():
        return None
    files = sorted(p.name for p in folder.glob("*.whl"))
    have = [WheelName.parse(f) for f in files]
    if sorted((w.name, w.version) for w in have) != sorted(pins.items()):
        return None
    return files


def fetch(cache: Path, dest: Path = WHEELS_DIR, requirements: Path = REQUIREMENTS) -> list[str]:
    """Download (or take from ``cache``) every target's wheels and link them into ``dest``;
    returns the file names."""
    pins = read_pins(requirements)
    wanted: dict[str, Path] = {}
    for platform, target in TARGETS.items():
        for py in target.pythons:
            folder = cache / f"{platform}-cp{py.replace('.', '')}"
            files = _complete(folder, pins)
            if files is None:
                shutil.rmtree(folder, ignore_errors=True)
                folder.mkdir(parents=True)
                cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps",
                       "--only-binary=:all:", "--implementation", "cp", "--python-version", py,
                       *(a for p in target.pip_platforms for a in ("--platform", p)),
                       "--dest", str(folder), "-r", str(requirements)]  # fmt: skip
                print(f"extension wheels: downloading for {platform}, Python {py}", file=sys.stderr)
                r = subprocess.run(cmd, capture_output=True, text=True)
                files = _complete(folder, pins)
                if r.returncode != 0 or files is None:
                    tail = "\n".join(r.stderr.strip().splitlines()[-5:])
                    raise SystemExit(
                        f"{requirements}: pip could not download the wheels for {platform}, "
                        f"Python {py} into {folder}:\n{tail}"
                    )
            for f in files:
                wanted.setdefault(f, folder / f)
    dest.mkdir(parents=True, exist_ok=True)
    for stale in dest.glob("*.whl"):
        if stale.name not in wanted:
            stale.unlink()
    for name, src in wanted.items():
        target = dest / name
        if target.is_file() and target.stat().st_size == src.stat().st_size:
            continue
        target.unlink(missing_ok=True)
        try:
            os.link(src, target)
        except OSError:
            shutil.copy2(src, target)
    return sorted(wanted)


def _manifest_errors(fetched: list[str] | None = None) -> list[str]:
    listed = manifest_wheels()
    errors = [
        f"{MANIFEST.name}: {e}"
        for e in check_wheel_set([os.path.basename(w) for w in listed], read_pins())
    ]
    errors += [f"{MANIFEST.name}: {w}: wheel paths must start with {WHEEL_PREFIX}" for w in listed
               if not w.startswith(WHEEL_PREFIX)]  # fmt: skip
    if fetched is not None:
        names = {os.path.basename(w) for w in listed}
        errors += [
            f"{MANIFEST.name}: lists {n}, which pip did not fetch"
            for n in sorted(names - set(fetched))
        ]
        errors += [
            f"{MANIFEST.name}: does not list {n}, which pip fetched"
            for n in sorted(set(fetched) - names)
        ]
    return errors


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="extension_wheels.py", description=__doc__.split("\n\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fetch", help="download the wheels into wheels/ and check the manifest")
    f.add_argument(
        "--write-manifest", action="store_true", help="rewrite the manifest's wheels list"
    )
    f.add_argument("--cache", type=Path, default=Path(os.environ.get("NS_WHEEL_CACHE", Path.home() / ".cache" / "neural_scenes" / "extension-wheels")))  # fmt: skip
    sub.add_parser("check", help="check the manifest's wheels list (offline)")
    args = parser.parse_args(argv)
    if args.command == "fetch":
        fetched = fetch(args.cache)
        if args.write_manifest:
            write_manifest_wheels(MANIFEST, fetched)
        errors = _manifest_errors(fetched)
    else:
        errors = _manifest_errors()
    for e in errors:
        print(f"error: {e}", file=sys.stderr)
    if errors and args.command == "fetch" and not args.write_manifest:
        print(
            "(after changing a pin: scripts/extension_wheels.py fetch --write-manifest)",
            file=sys.stderr,
        )
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
