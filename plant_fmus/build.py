"""Build the WMRPlant source-code FMUs: FMI 2.0 and FMI 3.0, binaries for one or more platforms.

    build_fmu(out_dir, force=False, platforms=None, fmi_version="2.0") -> out_dir/WMRPlant.fmu
        (FMI 3.0: out_dir/WMRPlant-fmi3.fmu)
    build_all(out_dir, force=False, platforms=None) -> [FMI 2.0 FMU, FMI 3.0 FMU]
    validate(path) -> list of problems (empty = valid), from fmpy
    describe_build(path) -> one line: FMI version, model version, binaries (compiler, baseline)
    default_fmu() / default_fmu3() -> a cached build (this platform) in plant_fmus/_build/

Each .fmu holds modelDescription.xml, sources/ (model.c, model.h, config.h and the FMI layer of
its version, fmi2.c or fmi3.c, with sources/buildDescription.xml: any FMI importer can compile
it, e.g. ``fmpy compile``), documentation/ (index.html generated from the variables, the
licence) and binaries/<platform>/WMRPlant.<so|dll|dylib> for each platform asked for:

* this machine's platform, with its C compiler (CC, else gcc, else cc);
* ``win64``: cross-compiled with mingw-w64 (``x86_64-w64-mingw32-gcc``; Debian package
  gcc-mingw-w64-x86-64-win32), libgcc linked statically: the DLL imports KERNEL32.dll and
  msvcrt.dll only.

On x86-64 Linux the binary binds exp to its first glibc version (``-DWMR_GLIBC_COMPAT``, model.c's
``.symver``); its newest symbol version is GLIBC_2.2.5, so it loads on glibc 2.17 (the
manylinux2014 baseline, RHEL/CentOS 7) and every later one. The build checks this with
``objdump -T`` and refuses a binary that needs more.

A sha256 over the build inputs (sources, modelDescription.xml, the generator describe.py,
compilers and flags, platforms) is recorded in ``<fmu>.json``; an FMU is rebuilt only when it
changes, when the .fmu no longer matches its recorded hash, or when forced. Builds take a file
lock and replace the .fmu atomically, so concurrent test runs in one checkout do not trip over
each other. ``generationDateAndTime`` is the build's time (``SOURCE_DATE_EPOCH`` if set); the
archive is otherwise byte-for-byte a function of its inputs.
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
import zipfile
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from wmr_cosim.errors import UserError

from . import describe

MODEL_IDENTIFIER = "WMRPlant"
PACKAGE_DIR = Path(__file__).resolve().parent
SOURCE_DIR = PACKAGE_DIR / "c"
MODEL_DESCRIPTION = PACKAGE_DIR / "modelDescription.xml"
DEFAULT_BUILD_DIR = PACKAGE_DIR / "_build"
FMI_VERSIONS = ("2.0", "3.0")
LAYER = {"2.0": "fmi2.c", "3.0": "fmi3.c"}
FMU_FILE = {"2.0": f"{MODEL_IDENTIFIER}.fmu", "3.0": f"{MODEL_IDENTIFIER}-fmi3.fmu"}
SHARED_SOURCES = ("model.c", "model.h", "config.h")
GLIBC_BASELINE = (2, 17)  # manylinux2014; the binary's newest symbol version must not exceed it

# -ffp-contract=off: no fused multiply-add, so the binary computes the same doubles as the Python
# reference on every x86-64 / aarch64 build.
CFLAGS = ("-shared", "-fPIC", "-O2", "-std=c99", "-ffp-contract=off",
          "-fvisibility=hidden", "-Wall", "-Wextra")
LIBS = ("-lm",)
MINGW = "x86_64-w64-mingw32-gcc"
# Windows: only the FMI functions are exported (FMIx_Export is __declspec(dllexport)); libgcc static
WIN_CFLAGS = ("-shared", "-O2", "-std=c99", "-ffp-contract=off", "-Wall", "-Wextra", "-Werror",
              "-static-libgcc", "-Wl,--no-insert-timestamp")
_RECIPE_VERSION = "2"  # bump when the layout of the .fmu changes


class BuildOutputError(UserError):
    """`build-fmu --out` names something that is not, and cannot become, a directory (one line)."""


class PlatformError(UserError):
    """A platform that cannot be built here (unknown, or its compiler is missing) (one line)."""


@dataclass(frozen=True)
class Target:
    """One binary: FMI 2.0 and 3.0 platform names, file suffix, compiler, flags."""

    name: str
    fmi3_name: str
    ext: str
    cc: str
    cflags: tuple[str, ...]
    libs: tuple[str, ...]

    def binary(self, fmi_version: str) -> str:
        folder = self.name if fmi_version.startswith("2") else self.fmi3_name
        return f"binaries/{folder}/{MODEL_IDENTIFIER}{self.ext}"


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


def host_target() -> Target:
    import fmpy

    flags = CFLAGS
    if fmpy.platform_tuple == "x86_64-linux":
        flags += ("-DWMR_GLIBC_COMPAT",)  # exp@GLIBC_2.2.5 (model.c): loads on glibc >= 2.17
    return Target(fmpy.platform, fmpy.platform_tuple, fmpy.sharedLibraryExtension, _compiler(), flags, LIBS)


def targets(platforms=None) -> list[Target]:
    """The targets of `platforms` (names, or a comma-separated string; None: this machine's)."""
    if isinstance(platforms, str):
        platforms = [p for p in platforms.split(",") if p.strip()]
    host = host_target()
    names = [p.strip() for p in (platforms or [host.name])]
    out: list[Target] = []
    for name in names:
        if name == host.name:
            t = host
        elif name == "win64":
            if not shutil.which(MINGW):
                raise PlatformError(f"--platforms win64 needs {MINGW} (mingw-w64; Debian: apt-get install "
                                    "gcc-mingw-w64-x86-64-win32)")
            t = Target("win64", "x86_64-windows", ".dll", MINGW, WIN_CFLAGS, ())
        else:
            raise PlatformError(f"--platforms: cannot build {name!r} here (this machine builds {host.name} and, "
                                "with mingw-w64, win64)")
        if t not in out:
            out.append(t)
    return out


def source_files(fmi_version: str = "2.0") -> list[Path]:
    """The files shipped in sources/ of the FMU of `fmi_version`: the model and its FMI layer."""
    files = [SOURCE_DIR / n for n in (*SHARED_SOURCES, LAYER[fmi_version])]
    missing = [p.name for p in files if not p.is_file()]
    if missing:
        raise RuntimeError(f"missing C sources in {SOURCE_DIR}: {missing}")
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


def _sources_to_compile(fmi_version: str) -> list[str]:
    return compiled_sources() if fmi_version == "2.0" else [*describe.MODEL_SOURCES, LAYER["3.0"]]


def _compiler_id(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        return out.stdout.splitlines()[0] if out.stdout else cc
    except (OSError, subprocess.SubprocessError):
        return cc


def build_hash(fmi_version: str = "2.0", platforms=None) -> str:
    """sha256 over everything that determines the .fmu (but its generation time)."""
    h = hashlib.sha256()
    h.update(f"recipe {_RECIPE_VERSION} fmi {fmi_version}\n".encode())
    for t in targets(platforms):
        h.update(f"target {t.name} {t.fmi3_name} {t.ext} cc {_compiler_id(t.cc)} "
                 f"flags {' '.join(t.cflags + t.libs)}\n".encode())
    for path in [MODEL_DESCRIPTION, PACKAGE_DIR / "describe.py", *source_files(fmi_version)]:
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


def _compile(target: Target, sources_dir: Path, names: list[str], out: Path) -> None:
    cmd = [target.cc, *target.cflags, "-I", str(sources_dir), "-I", str(_fmi_headers_dir()),
           *[str(sources_dir / n) for n in names], "-o", str(out), *target.libs]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"compiling {MODEL_IDENTIFIER} for {target.name} failed:\n{' '.join(cmd)}\n{res.stderr}")


def glibc_versions(binary: Path) -> list[tuple[int, ...]] | None:
    """The GLIBC_x.y symbol versions `binary` needs (objdump -T), or None where objdump is missing."""
    objdump = shutil.which("objdump")
    if not objdump:
        return None
    out = subprocess.run([objdump, "-T", str(binary)], capture_output=True, text=True, check=True).stdout
    return sorted({tuple(int(x) for x in m.split(".")) for m in re.findall(r"\bGLIBC_([0-9.]+)\b", out)})


def _binary_report(target: Target, binary: Path) -> dict:
    info = {"compiler": _compiler_id(target.cc), "cflags": list(target.cflags + target.libs),
            "sha256": _file_sha256(binary)}
    if target.ext == ".so" and target.fmi3_name.endswith("-linux"):
        versions = glibc_versions(binary)
        if versions is not None:
            newest = max(versions) if versions else (0,)
            if newest > GLIBC_BASELINE:
                raise RuntimeError(f"{binary.name} for {target.name} needs GLIBC_{'.'.join(map(str, newest))}, newer "
                                   f"than the baseline {'.'.join(map(str, GLIBC_BASELINE))}")
            info["glibc_newest_symbol"] = ".".join(map(str, newest))
            info["glibc_baseline"] = ".".join(map(str, GLIBC_BASELINE))
    return info


def _generation_time() -> str:
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    t = time.gmtime(int(epoch)) if epoch and epoch.isdigit() else time.gmtime()
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", t)


def _model_description(fmi_version: str, when: str) -> str:
    xml = MODEL_DESCRIPTION.read_text()
    if fmi_version == "2.0":
        return describe.stamp_generation_time(xml, when)
    return describe.fmi3_model_description(describe.stamp_generation_time(xml, when), when)


def _layout(root: Path, fmi_version: str, when: str) -> None:
    """Everything of the .fmu but its binaries, under root."""
    (root / "sources").mkdir(parents=True)
    (root / "documentation" / "licenses").mkdir(parents=True)
    md = _model_description(fmi_version, when)
    (root / "modelDescription.xml").write_text(md)
    for src in source_files(fmi_version):
        shutil.copy2(src, root / "sources" / src.name)
    (root / "sources" / "buildDescription.xml").write_text(
        describe.build_description(MODEL_IDENTIFIER, LAYER[fmi_version], fmi_version))
    fmi2_md = describe.stamp_generation_time(MODEL_DESCRIPTION.read_text(), when)
    (root / "documentation" / "index.html").write_text(describe.documentation_html(fmi2_md, fmi_version))
    (root / "documentation" / "licenses" / "license.txt").write_text(describe.LICENSE_TEXT)


def build_fmu(out_dir: Path, force: bool = False, platforms=None, fmi_version: str = "2.0") -> Path:
    """Build ``out_dir/WMRPlant.fmu`` (FMI 3.0: ``WMRPlant-fmi3.fmu``) with binaries for `platforms`
    (default: this machine's) if its inputs changed (or if forced); return its path.

    An up-to-date FMU is returned as it is, so a user who may read but not write ``out_dir``
    (an installation built by its owner) can use it. BuildOutputError (one line) if ``out_dir``
    is a file, a dangling symlink, or not writable when a build is needed; PlatformError for a
    platform that cannot be built here."""
    if fmi_version not in FMI_VERSIONS:
        raise ValueError(f"fmi_version must be one of {FMI_VERSIONS}, got {fmi_version!r}")
    chosen = targets(platforms)
    digest = build_hash(fmi_version=fmi_version, platforms=[t.name for t in chosen])
    name = FMU_FILE[fmi_version]
    if not force and os.path.isdir(out_dir):
        fmu = Path(out_dir).resolve() / name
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
    fmu = out_dir / name
    try:
        return _build(out_dir, fmu, digest, force, chosen, fmi_version)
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


def _build(out_dir: Path, fmu: Path, digest: str, force: bool, chosen, fmi_version: str) -> Path:
    """`build_fmu` once `out_dir` exists: compile and zip under its lock."""
    if not force and _up_to_date(fmu, digest):
        return fmu
    with _locked(out_dir):
        if not force and _up_to_date(fmu, digest):  # built meanwhile by someone else
            return fmu
        when = _generation_time()
        names = _sources_to_compile(fmi_version)
        binaries = {}
        with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
            root = Path(tmp) / "fmu"
            _layout(root, fmi_version, when)
            for t in chosen:
                binary = root / t.binary(fmi_version)
                binary.parent.mkdir(parents=True)
                _compile(t, root / "sources", names, binary)
                binaries[t.name] = {**_binary_report(t, binary), "binary": t.binary(fmi_version)}
            tmp_fmu = Path(tmp) / fmu.name
            _zip_dir(root, tmp_fmu)
            os.replace(tmp_fmu, fmu)
        info = {
            "build_sha256": digest,
            "fmu_sha256": _file_sha256(fmu),
            "fmi_version": fmi_version,
            "model_version": ET.parse(MODEL_DESCRIPTION).getroot().get("version"),
            "sources": [p.name for p in source_files(fmi_version)],
            "compiled": names,
            "platforms": binaries,
            "generation_date_and_time": when,
            "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        stamp = _stamp_path(fmu)
        tmp_stamp = stamp.with_name(stamp.name + ".tmp")
        tmp_stamp.write_text(json.dumps(info, indent=2) + "\n")
        os.replace(tmp_stamp, stamp)
    return fmu


def build_all(out_dir: Path, force: bool = False, platforms=None) -> list[Path]:
    """The FMI 2.0 and the FMI 3.0 FMU, each with binaries for `platforms`."""
    return [build_fmu(out_dir, force=force, platforms=platforms, fmi_version=v) for v in FMI_VERSIONS]


def describe_build(fmu: Path) -> str:
    """What `fmu` is, from its build record: FMI version, model version, each binary."""
    info = json.loads(_stamp_path(Path(fmu)).read_text())
    parts = []
    for name, b in info["platforms"].items():
        extra = f", glibc >= {b['glibc_baseline']} (newest symbol GLIBC_{b['glibc_newest_symbol']})" \
            if "glibc_baseline" in b else ""
        parts.append(f"{name} ({b['compiler']}{extra})")
    return (f"FMI {info['fmi_version']} co-simulation, {MODEL_IDENTIFIER} {info['model_version']}, "
            f"binaries: {'; '.join(parts)}; sources: {' '.join(info['compiled'])} + buildDescription.xml")


def validate(path: Path) -> list[str]:
    """Problems fmpy finds in the FMU (XML schema, variables, ModelStructure); [] = valid."""
    from fmpy.validation import validate_fmu

    return list(validate_fmu(str(path)))


def _default(fmi_version: str) -> Path:
    try:
        return build_fmu(DEFAULT_BUILD_DIR, fmi_version=fmi_version)
    except BuildOutputError as exc:  # not the user's --out: say which file and what to do
        raise BuildOutputError(f"the plant FMU in {DEFAULT_BUILD_DIR} needs building (its sources changed or it "
                               f"is missing) and this user cannot ({str(exc).split(': ', 1)[-1]}); run "
                               "`wmr-cosim build-fmu` once as the owner of the installation") from None


def default_fmu() -> Path:
    """The FMI 2.0 FMU built (if needed) into plant_fmus/_build/ (git-ignored)."""
    return _default("2.0")


def default_fmu3() -> Path:
    """The FMI 3.0 FMU built (if needed) into plant_fmus/_build/ (git-ignored)."""
    return _default("3.0")
