"""The WMRPlant FMUs as artefacts for other tools: static linking, the buildDescription, the
binaries for linux64 (glibc baseline) and win64, documentation and metadata.

Independent expectations: the FMI 2.0 standard's list of Co-Simulation functions and the FMI 3.0
header's (fmpy's copy), binutils (nm, objdump, mingw-w64's objdump), the FMI 3.0 buildDescription
schema (fmpy's copy), a second source FMU and a C main program written here, and PlantFMU's
outputs (bit for bit, printed as C hex floats).
"""
from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
import zipfile
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.plant_fmus import OUTPUT_NAMES, PlantFMU, PlantFMU3
from wmr_cosim.plant_fmus import build as build_mod

MINGW = "x86_64-w64-mingw32-gcc"
MINGW_OBJDUMP = "x86_64-w64-mingw32-objdump"
HEADERS = Path(build_mod._fmi_headers_dir())

# FMI 2.0 (sections 2.1 and 4.2): the common functions and those of Co-Simulation
FMI2_CS_FUNCTIONS = {f"fmi2{n}" for n in (
    "GetTypesPlatform GetVersion SetDebugLogging Instantiate FreeInstance SetupExperiment "
    "EnterInitializationMode ExitInitializationMode Terminate Reset GetReal GetInteger GetBoolean GetString "
    "SetReal SetInteger SetBoolean SetString GetFMUstate SetFMUstate FreeFMUstate SerializedFMUstateSize "
    "SerializeFMUstate DeSerializeFMUstate GetDirectionalDerivative SetRealInputDerivatives "
    "GetRealOutputDerivatives DoStep CancelStep GetStatus GetRealStatus GetIntegerStatus GetBooleanStatus "
    "GetStringStatus").split()}


def fmi3_functions() -> set[str]:
    """Every function the FMI 3.0 header declares (an FMU exports them all)."""
    return set(re.findall(r"FMI3_Export\s+fmi3\w+TYPE\s+(fmi3\w+)\s*;", (HEADERS / "fmi3Functions.h").read_text()))


def u_sines(t: float) -> tuple[float, float]:
    return 6.0 * math.sin(2.0 * t), 5.0 * math.sin(1.1 * t + 0.5)


def require_mingw() -> None:
    if shutil.which(MINGW) and shutil.which(MINGW_OBJDUMP):
        return
    if os.environ.get("CI") == "true":
        pytest.fail(f"{MINGW} missing in CI (.ci/run installs gcc-mingw-w64-x86-64-win32)")
    pytest.skip(f"{MINGW} / {MINGW_OBJDUMP} not installed (Debian: apt-get install gcc-mingw-w64-x86-64-win32)")


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """Both FMUs with binaries for linux64 and, where mingw-w64 is installed, win64."""
    platforms = ["linux64"] + (["win64"] if shutil.which(MINGW) else [])
    out = tmp_path_factory.mktemp("fmus")
    return dict(zip(build_mod.FMI_VERSIONS, build_mod.build_all(out, platforms=platforms)))


def extract(fmu: Path, dest: Path) -> Path:
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(dest)
    return dest


# =============================================================================
# static linking beside another source FMU
# =============================================================================
OTHER_FMU = r"""
/* a second source FMU ("Gain", y = 2 u) with the internal names many source FMUs use */
#include <stdlib.h>
#include "fmi2Functions.h"
typedef struct { double u, y; } Gain;
void logError(void) {}
void logEvent(void) {}
void setStartValues(Gain *g) { g->u = 0; g->y = 0; }
void calculateValues(Gain *g) { g->y = 2 * g->u; }
int doStep(Gain *g) { calculateValues(g); return 0; }
int getReal(void) { return 0; }
int setReal(void) { return 0; }
int checkReal(void) { return 0; }
int validateModelData(void) { return 0; }
fmi2Component fmi2Instantiate(fmi2String n, fmi2Type t, fmi2String g, fmi2String r,
                              const fmi2CallbackFunctions *f, fmi2Boolean v, fmi2Boolean l) {
    Gain *x = calloc(1, sizeof(Gain)); (void)n; (void)t; (void)g; (void)r; (void)f; (void)v; (void)l;
    setStartValues(x); return x;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    (void)vr; if (n) ((Gain *)c)->u = v[0]; return fmi2OK;
}
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean b) {
    (void)t; (void)h; (void)b; return doStep((Gain *)c) ? fmi2Error : fmi2OK;
}
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    (void)vr; if (n) v[0] = ((Gain *)c)->y; return fmi2OK;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
"""

MAIN = r"""
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include "fmi2FunctionTypes.h"
#define BOTH(T, F) T WMRPlant_##F; T Gain_##F;
BOTH(fmi2InstantiateTYPE, fmi2Instantiate)
BOTH(fmi2SetRealTYPE, fmi2SetReal)
BOTH(fmi2GetRealTYPE, fmi2GetReal)
BOTH(fmi2DoStepTYPE, fmi2DoStep)
BOTH(fmi2FreeInstanceTYPE, fmi2FreeInstance)
fmi2SetupExperimentTYPE WMRPlant_fmi2SetupExperiment;
fmi2EnterInitializationModeTYPE WMRPlant_fmi2EnterInitializationMode;
fmi2ExitInitializationModeTYPE WMRPlant_fmi2ExitInitializationMode;

static void logger(fmi2ComponentEnvironment e, fmi2String i, fmi2Status s, fmi2String c, fmi2String m, ...) {
    (void)e; (void)i; (void)c; fprintf(stderr, "[%d] %s\n", (int)s, m);
}

int main(int argc, char **argv) {
    const fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    const int n = atoi(argv[1]);
    const double dt = 1e-3;
    fmi2Component p = WMRPlant_fmi2Instantiate("robot", fmi2CoSimulation, GUID, "", &cb, fmi2False, fmi2False);
    fmi2Component g = Gain_fmi2Instantiate("gain", fmi2CoSimulation, "", "", &cb, fmi2False, fmi2False);
    const fmi2ValueReference vin[2] = {1, 2}, vout[9] = {3, 4, 5, 6, 7, 8, 9, 10, 11}, v0 = 0;
    double t = 0.0, u[2], y[9], gy;
    int k, j;
    if (!p || !g) return 2;
    if (WMRPlant_fmi2SetupExperiment(p, fmi2False, 0, 0.0, fmi2False, 0) ||
        WMRPlant_fmi2EnterInitializationMode(p) || WMRPlant_fmi2ExitInitializationMode(p)) return 3;
    for (k = 0; k < n; k++) {
        u[0] = 6.0 * sin(2.0 * t);
        u[1] = 5.0 * sin(1.1 * t + 0.5);
        if (WMRPlant_fmi2SetReal(p, vin, 2, u) || WMRPlant_fmi2DoStep(p, t, dt, fmi2True)) return 4;
        t += dt;
        if (WMRPlant_fmi2GetReal(p, vout, 9, y)) return 5;
        Gain_fmi2SetReal(g, &v0, 1, &y[3]);
        Gain_fmi2DoStep(g, t, dt, fmi2True);
        Gain_fmi2GetReal(g, &v0, 1, &gy);
        for (j = 0; j < 9; j++) printf("%a ", y[j]);
        printf("%a\n", gy);
    }
    WMRPlant_fmi2FreeInstance(p);
    Gain_fmi2FreeInstance(g);
    return 0;
}
"""


def standard_fmi2_headers(dest: Path) -> Path:
    """fmpy's copy of the FMI 2.0 headers with the standard's FMI2_FUNCTION_PREFIX rule restored
    (fmpy's fmi2Functions.h always says ``#define fmi2FullName(name) name``; the standard's pastes
    the prefix in front, which is what static linking relies on)."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):
        shutil.copy2(HEADERS / name, dest / name)
    text = (dest / "fmi2Functions.h").read_text()
    plain = "#define fmi2FullName(name) name"
    assert text.count(plain) == 1
    (dest / "fmi2Functions.h").write_text(text.replace(plain, """#if defined(FMI2_FUNCTION_PREFIX)
  #define fmi2Paste(a,b)     a ## b
  #define fmi2PasteB(a,b)    fmi2Paste(a,b)
  #define fmi2FullName(name) fmi2PasteB(FMI2_FUNCTION_PREFIX, name)
#else
  #define fmi2FullName(name) name
#endif"""))
    return dest


def _cc(*args, cwd):
    res = subprocess.run(["gcc", *args], cwd=cwd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return res


def _defined_globals(objects, cwd) -> set[str]:
    out = subprocess.run(["nm", "-g", "--defined-only", *objects], cwd=cwd, capture_output=True, text=True,
                         check=True).stdout
    return {line.split()[-1] for line in out.splitlines() if re.match(r"^[0-9a-f]+ [A-Z] ", line)}


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_every_extern_symbol_carries_the_prefix(fmus, tmp_path, version):
    """With FMIx_FUNCTION_PREFIX every symbol the objects define is the prefix's (no setStartValues,
    doStep, logError, ... to collide with another FMU's)."""
    src = extract(fmus[version], tmp_path / "fmu") / "sources"
    macro = "FMI2_FUNCTION_PREFIX" if version == "2.0" else "FMI3_FUNCTION_PREFIX"
    headers = standard_fmi2_headers(tmp_path / "h") if version == "2.0" else HEADERS
    layer = build_mod.LAYER[version]
    _cc("-c", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-D{macro}=WMRPlant_", "-I.", "-I", str(headers),
        "model.c", layer, cwd=src)
    names = _defined_globals(["model.o", layer.replace(".c", ".o")], src)
    assert names and all(n.startswith("WMRPlant_") for n in names), sorted(n for n in names if not n.startswith("WMRPlant_"))
    expected = FMI2_CS_FUNCTIONS if version == "2.0" else fmi3_functions()
    assert {n[len("WMRPlant_"):] for n in names if n.startswith("WMRPlant_fmi")} == expected


def test_static_linking_beside_another_source_fmu(fmus, tmp_path):
    """WMRPlant and a second source FMU whose internal functions have the common names, linked into
    one program: it links, both work, and WMRPlant's outputs are PlantFMU's bit for bit."""
    src = extract(fmus["2.0"], tmp_path / "fmu") / "sources"
    work = tmp_path / "prog"
    work.mkdir()
    (work / "gain.c").write_text(OTHER_FMU)
    guid = ET.parse(src.parent / "modelDescription.xml").getroot().get("guid")
    (work / "main.c").write_text(MAIN.replace("GUID", f'"{guid}"'))
    flags = ["-std=c99", "-O2", "-ffp-contract=off", "-I", str(standard_fmi2_headers(tmp_path / "h"))]
    _cc("-c", *flags, "-DFMI2_FUNCTION_PREFIX=WMRPlant_", "-I", str(src), str(src / "model.c"), str(src / "fmi2.c"),
        cwd=work)
    _cc("-c", *flags, "-DFMI2_FUNCTION_PREFIX=Gain_", "gain.c", cwd=work)
    _cc(*flags, "main.c", "model.o", "fmi2.o", "gain.o", "-o", "prog", "-lm", cwd=work)
    n = 2000
    res = subprocess.run([str(work / "prog"), str(n)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    rows = np.array([[float.fromhex(x) for x in line.split()] for line in res.stdout.splitlines()])
    with PlantFMU(fmus["2.0"]) as plant:
        expected = np.array([plant.step(*u_sines(plant.time), 1e-3) for _ in range(n)])
    assert rows.shape == (n, 10)
    assert np.array_equal(rows[:, :9], expected)
    assert np.array_equal(rows[:, 9], 2 * expected[:, OUTPUT_NAMES.index("v")])  # the other FMU works too


# =============================================================================
# buildDescription, fmpy compile
# =============================================================================
@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_build_description_is_valid_and_builds_the_fmu(fmus, tmp_path, version):
    """sources/buildDescription.xml (FMI 3.0 schema, which FMI 2.0.4 adopts) names every file to
    compile; gcc given only what it says (language, files, include directories, libraries) builds
    a library with the version's functions."""
    from fmpy.model_description import read_build_description

    root = extract(fmus[version], tmp_path)
    configs = read_build_description(str(root), validate=True)  # schema-validated by fmpy
    assert len(configs) == 1 and configs[0].modelIdentifier == "WMRPlant"
    (fs,) = configs[0].sourceFileSets
    assert fs.language == "C99" and fs.sourceFiles == ["model.c", build_mod.LAYER[version]]
    bd = ET.parse(root / "sources" / "buildDescription.xml").getroot()
    includes = [e.get("name") for e in bd.iter("IncludeDirectory")]
    libs = [f"-l{e.get('name')}" for e in bd.iter("Library")]
    shipped = {p.name for p in (root / "sources").iterdir()}
    assert set(fs.sourceFiles) <= shipped and {"model.h", "config.h"} <= shipped
    _cc("-shared", "-fPIC", "-std=c99", *[f"-I{root / 'sources' / d}" for d in includes], "-I", str(HEADERS),
        *[str(root / "sources" / f) for f in fs.sourceFiles], "-o", str(tmp_path / "lib.so"), *libs, cwd=tmp_path)
    out = subprocess.run(["nm", "-D", "--defined-only", str(tmp_path / "lib.so")], capture_output=True, text=True).stdout
    exported = {line.split()[-1] for line in out.splitlines() if " T " in line}
    assert exported == (FMI2_CS_FUNCTIONS if version == "2.0" else fmi3_functions())


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed (fmpy compile builds with CMake)")
def test_fmpy_compile_of_the_fmi3_sources_is_bit_identical(fmus, tmp_path):
    """`fmpy compile` (fmpy.build.build_platform_binary, CMake, the buildDescription) rebuilds the
    FMI 3.0 binary; the result steps bit for bit as the shipped one, through reversals."""
    from fmpy.build import build_platform_binary

    root = extract(fmus["3.0"], tmp_path / "x")
    shutil.rmtree(root / "binaries")
    build_platform_binary(str(root.resolve()))
    assert (root / "binaries" / "x86_64-linux" / "WMRPlant.so").is_file()
    rebuilt = Path(shutil.make_archive(str(tmp_path / "rebuilt"), "zip", root)).rename(tmp_path / "rebuilt.fmu")
    runs = []
    for path in (fmus["3.0"], rebuilt):
        with PlantFMU3(path, {"L_a": 1e-3}) as plant:
            runs.append(np.array([plant.step(*u_sines(plant.time), 1e-3) for _ in range(5000)]))
    assert np.array_equal(*runs) and np.count_nonzero(np.diff(np.sign(runs[0][:, 3]))) >= 2


# =============================================================================
# binaries: linux64 against an old glibc, win64 with mingw-w64
# =============================================================================
def _glibc(versions_text: str) -> list[tuple[int, ...]]:
    return [tuple(map(int, v.split("."))) for v in re.findall(r"\bGLIBC_([0-9.]+)\b", versions_text)]


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_linux64_binary_needs_nothing_newer_than_glibc_2_17(fmus, tmp_path, version):
    """objdump -T: no symbol version newer than GLIBC_2.17 (manylinux2014); objdump -p: it needs
    libm and libc only; nm -D: it exports exactly the FMI functions of its version."""
    root = extract(fmus[version], tmp_path)
    so = root / ("binaries/linux64/WMRPlant.so" if version == "2.0" else "binaries/x86_64-linux/WMRPlant.so")
    dyn = subprocess.run(["objdump", "-T", str(so)], capture_output=True, text=True, check=True).stdout
    versions = _glibc(dyn)
    assert versions and max(versions) <= (2, 17), sorted(set(versions))
    assert "exp" in dyn  # the symbol that would need GLIBC_2.29 unbound
    needed = re.findall(r"NEEDED\s+(\S+)", subprocess.run(["objdump", "-p", str(so)], capture_output=True,
                                                          text=True, check=True).stdout)
    assert set(needed) <= {"libm.so.6", "libc.so.6"}
    out = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True, check=True).stdout
    exported = {line.split()[-1] for line in out.splitlines() if " T " in line}
    assert exported == (FMI2_CS_FUNCTIONS if version == "2.0" else fmi3_functions())


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_win64_dll_exports_the_fmi_functions_and_imports_only_the_c_runtime(fmus, tmp_path, version):
    require_mingw()
    root = extract(fmus[version], tmp_path)
    dll = root / ("binaries/win64/WMRPlant.dll" if version == "2.0" else "binaries/x86_64-windows/WMRPlant.dll")
    info = subprocess.run([MINGW_OBJDUMP, "-p", str(dll)], capture_output=True, text=True, check=True).stdout
    assert "file format pei-x86-64" in subprocess.run([MINGW_OBJDUMP, "-f", str(dll)], capture_output=True,
                                                      text=True, check=True).stdout
    table = info.split("[Ordinal/Name Pointer] Table")[1].split("\n\n")[0]
    exports = set(re.findall(r"\]\s+(fmi\w+)", table))
    assert exports == (FMI2_CS_FUNCTIONS if version == "2.0" else fmi3_functions())
    assert not re.findall(r"\]\s+(?!fmi)(\w+)", table)  # nothing else
    assert set(re.findall(r"DLL Name: (\S+)", info)) == {"KERNEL32.dll", "msvcrt.dll"}


# =============================================================================
# documentation, licence, metadata
# =============================================================================
class _Table(HTMLParser):
    def __init__(self):
        super().__init__()
        self.rows, self._row, self._cell = [], None, None

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self._row = []
        elif tag == "td" and self._row is not None:
            self._cell = ""

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None:
            self._row.append(self._cell.strip())
            self._cell = None
        elif tag == "tr" and self._row:
            self.rows.append(self._row)
            self._row = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_documentation_lists_every_variable_and_the_licence_is_shipped(fmus, version):
    from fmpy import read_model_description

    md = read_model_description(str(fmus[version]))
    with zipfile.ZipFile(fmus[version]) as zf:
        page = zf.read("documentation/index.html").decode()
        licence = zf.read("documentation/licenses/license.txt").decode()
    table = _Table()
    table.feed(page)
    assert [r[0] for r in table.rows] == [v.name for v in md.modelVariables]
    for row, v in zip(table.rows, md.modelVariables):
        assert row[1] == str(v.valueReference) and row[4] == (v.unit or "1") and row[5] == (v.start or "")
        assert row[7] == (v.description or "")
        assert row[6] == ("≥ 0" if v.min == "0" else "")
    assert "stick" in page and "|F| &lt;= f_v" in page and f"FMI {version}" in page
    assert licence.startswith("MIT License") and "Permission is hereby granted" in licence
    assert md.author and md.version == "1.1" and md.license.startswith("MIT") and md.copyright
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", md.generationDateAndTime)


def test_generation_time_follows_source_date_epoch(tmp_path, monkeypatch):
    from fmpy import read_model_description

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    a = build_mod.build_fmu(tmp_path / "a")
    b = build_mod.build_fmu(tmp_path / "b")
    assert read_model_description(str(a)).generationDateAndTime == "2023-11-14T22:13:20Z"
    assert a.read_bytes() == b.read_bytes()  # reproducible: the archive is a function of its inputs
