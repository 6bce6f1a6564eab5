"""Build the WMRPlant source-code FMU (C sources + a binary for this platform).

    build_fmu(out_dir, force=False) -> out_dir/WMRPlant.fmu
    validate(path) -> list of problems (empty = valid), from fmpy
    default_fmu() -> path of a cached build in plant_fmus/_build/

The .fmu holds modelDescription.xml, sources/ (everything in plant_fmus/c/, so
any FMI importer can compile it, e.g. ``fmpy compile``) and
binaries/<platform>/WMRPlant.<so|dylib>, compiled here with the C compiler
directly (``cc -shared -fPIC -O2 -I <fmpy>/c-code ... -lm``).

A sha256 over the build inputs (sources, modelDescription.xml, compiler and
flags) is recorded in ``out_dir/WMRPlant.fmu.json``; the FMU is rebuilt only
when it changes, when the .fmu no longer matches its recorded hash, or when
forced.  Builds take a file lock and replace the .fmu atomically, so
concurrent test runs in one checkout do not trip over each other.
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import time
import zipfile
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from pathlib import Path

from wmr_cosim.errors import UserError

MODEL_IDENTIFIER = "WMRPlant"
PACKAGE_DIR = Path(__file__).resolve().parent
SOURCE_DIR = PACKAGE_DIR / "c"
MODEL_DESCRIPTION = PACKAGE_DIR / "modelDescription.xml"
DEFAULT_BUILD_DIR = PACKAGE_DIR / "_build"

# -ffp-contract=off: no fused multiply-add, so the binary computes the same
# doubles as the Python reference on every x86-64 / aarch64 build.
CFLAGS = ("-shared", "-fPIC", "-O2", "-std=c99", "-ffp-contract=off",
          "-fvisibility=hidden", "-Wall", "-Wextra")
LIBS = ("-lm",)
_RECIPE_VERSION = "1"  # bump when the layout of the .fmu changes


class BuildOutputError(UserError):
    """`build-fmu --out` names something that is not, and cannot become, a directory (one line)."""


def _check_out_dir(out_dir: Path) -> None:
    raw = Path(out_dir)
    for p in (raw, *raw.parents):  # the first existing component decides
        if os.path.lexists(p):
            if os.path.islink(p) and not os.path.exists(p):
                raise BuildOutputError(f"--out {raw}: {p} is a symlink to {os.path.realpath(p)}, which does not exist")
            if not os.path.isdir(p):
                raise BuildOutputError(f"--out {raw}: {p} exists and is not a directory")
            if not os.access(p, os.W_OK | os.X_OK):
                raise BuildOutputError(f"--out {raw}: cannot write in {p}")
            return


def _fmi_headers_dir() -> Path:
    import fmpy

    return Path(fmpy.__file__).resolve().parent / "c-code"


def _platform() -> tuple[str, str]:
    import fmpy

    return fmpy.platform, fmpy.sharedLibraryExtension


def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        raise RuntimeError("no C compiler found (install gcc or set CC)")
    return cc


def source_files() -> list[Path]:
    """Every file shipped in sources/: the C files and headers in plant_fmus/c/."""
    files = sorted(p for p in SOURCE_DIR.iterdir() if p.suffix in (".c", ".h"))
    if not files:
        raise RuntimeError(f"no C sources in {SOURCE_DIR}")
    return files


def compiled_sources() -> list[str]:
    """The <SourceFiles> of modelDescription.xml (the files an importer compiles)."""
    root = ET.parse(MODEL_DESCRIPTION).getroot()
    names = [f.get("name") for f in root.findall("./CoSimulation/SourceFiles/File")]
    if not names:
        raise RuntimeError("modelDescription.xml lists no <SourceFiles>")
    missing = [n for n in names if not (SOURCE_DIR / n).is_file()]
    if missing:
        raise RuntimeError(f"<SourceFiles> lists missing files: {missing}")
    return names


def _compiler_id(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        return out.stdout.splitlines()[0] if out.stdout else cc
    except (OSError, subprocess.SubprocessError):
        return cc


def build_hash(cc: str | None = None) -> str:
    """sha256 over everything that determines the .fmu."""
    cc = cc or _compiler()
    h = hashlib.sha256()
    h.update(f"recipe {_RECIPE_VERSION}\n".encode())
    h.update(f"cc {_compiler_id(cc)}\nflags {' '.join(CFLAGS + LIBS)}\n".encode())
    h.update(f"platform {'/'.join(_platform())}\n".encode())
    for path in [MODEL_DESCRIPTION, *source_files()]:
        data = path.read_bytes()
        h.update(f"file {path.name} {len(data)}\n".encode())
        h.update(data)
    return h.hexdigest()


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _stamp_path(fmu: Path) -> Path:
    return fmu.with_name(fmu.name + ".json")


def _up_to_date(fmu: Path, digest: str) -> bool:
    stamp = _stamp_path(fmu)
    if not (fmu.is_file() and stamp.is_file()):
        return False
    try:
        info = json.loads(stamp.read_text())
    except (OSError, ValueError):
        return False
    return info.get("build_sha256") == digest and info.get("fmu_sha256") == _file_sha256(fmu)


@contextmanager
def _locked(directory: Path):
    lock = open(directory / f".{MODEL_IDENTIFIER}.lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


def _zip_dir(src: Path, dest: Path) -> None:
    # fixed timestamps and order: the archive depends only on its contents
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(p for p in src.rglob("*") if p.is_file()):
            info = zipfile.ZipInfo(path.relative_to(src).as_posix(), date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())


def _compile(cc: str, sources_dir: Path, names: list[str], target: Path) -> None:
    cmd = [cc, *CFLAGS, "-I", str(sources_dir), "-I", str(_fmi_headers_dir()),
           *[str(sources_dir / n) for n in names], "-o", str(target), *LIBS]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"compiling {MODEL_IDENTIFIER} failed:\n{' '.join(cmd)}\n{res.stderr}")


def build_fmu(out_dir: Path, force: bool = False) -> Path:
    """Build ``out_dir/WMRPlant.fmu`` if its inputs changed (or if forced); return its path.

    An up-to-date FMU is returned as it is, so a user who may read but not write ``out_dir``
    (an installation built by its owner) can use it. BuildOutputError (one line) if ``out_dir``
    is a file, a dangling symlink, or not writable when a build is needed."""
    cc = _compiler()
    digest = build_hash(cc)
    if not force and os.path.isdir(out_dir):
        fmu = Path(out_dir).resolve() / f"{MODEL_IDENTIFIER}.fmu"
        if _up_to_date(fmu, digest):
            return fmu
    _check_out_dir(out_dir)
    raw = out_dir
    try:
        out_dir = Path(out_dir).resolve()
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # /proc/x, /sys/x, a name longer than NAME_MAX, ...: the kernel says no
        if exc.errno in _STORAGE_ERRNOS:
            raise
        raise BuildOutputError(f"--out {raw}: cannot create the directory "
                               f"({exc.strerror or exc})") from None
    fmu = out_dir / f"{MODEL_IDENTIFIER}.fmu"
    if not force and _up_to_date(fmu, digest):
        return fmu
    try:
        return _build(out_dir, fmu, cc, digest, force)
    except OSError as exc:
        if exc.errno in _STORAGE_ERRNOS or exc.filename is None or not _inside(exc.filename, out_dir):
            raise  # a full disk: exit 3 (the CLI); a compiler or source problem: not --out's
        raise BuildOutputError(f"--out {raw}: cannot write {exc.filename} ({exc.strerror or exc})") from None


_STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG})


def _inside(path, d: Path) -> bool:
    try:
        return Path(os.path.abspath(path)).is_relative_to(d)
    except (TypeError, ValueError):
        return False


def _build(out_dir: Path, fmu: Path, cc: str, digest: str, force: bool) -> Path:
    """`build_fmu` once `out_dir` exists: compile and zip under its lock."""
    with _locked(out_dir):
        if not force and _up_to_date(fmu, digest):  # built meanwhile by someone else
            return fmu
        platform, ext = _platform()
        names = compiled_sources()
        with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
            root = Path(tmp) / "fmu"
            (root / "sources").mkdir(parents=True)
            shutil.copy2(MODEL_DESCRIPTION, root / "modelDescription.xml")
            for src in source_files():
                shutil.copy2(src, root / "sources" / src.name)
            bindir = root / "binaries" / platform
            bindir.mkdir(parents=True)
            _compile(cc, root / "sources", names, bindir / f"{MODEL_IDENTIFIER}{ext}")
            tmp_fmu = Path(tmp) / fmu.name
            _zip_dir(root, tmp_fmu)
            os.replace(tmp_fmu, fmu)
        info = {
            "build_sha256": digest,
            "fmu_sha256": _file_sha256(fmu),
            "sources": [p.name for p in source_files()],
            "compiled": names,
            "compiler": _compiler_id(cc),
            "cflags": list(CFLAGS + LIBS),
            "platform": platform,
            "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        stamp = _stamp_path(fmu)
        tmp_stamp = stamp.with_name(stamp.name + ".tmp")
        tmp_stamp.write_text(json.dumps(info, indent=2) + "\n")
        os.replace(tmp_stamp, stamp)
    return fmu


def validate(path: Path) -> list[str]:
    """Problems fmpy finds in the FMU (XML schema, variables, ModelStructure); [] = valid."""
    from fmpy.validation import validate_fmu

    return list(validate_fmu(str(path)))


def default_fmu() -> Path:
    """The FMU built (if needed) into plant_fmus/_build/ (git-ignored)."""
    try:
        return build_fmu(DEFAULT_BUILD_DIR)
    except BuildOutputError as exc:  # not the user's --out: say which file and what to do
        raise BuildOutputError(f"the plant FMU in {DEFAULT_BUILD_DIR} needs building (its sources changed or it "
                               f"is missing) and this user cannot ({str(exc).split(': ', 1)[-1]}); run "
                               "`wmr-cosim build-fmu` once as the owner of the installation") from None
