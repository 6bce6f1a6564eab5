"""The texts of the WMRPlant FMUs that are derived, not written: all from modelDescription.xml.

    stamp_generation_time(xml, when) -> the FMI 2.0 model description with generationDateAndTime
    fmi3_model_description(xml, when) -> the FMI 3.0 model description (same variables, value
        references, units, start values, ranges and dependencies)
    build_description(layer) -> sources/buildDescription.xml (FMI 3.0 form, which FMI 2.0.4 adopts)
    documentation_html(xml, fmi_version) -> documentation/index.html
    LICENSE_TEXT -> documentation/licenses/license.txt

The hand-written modelDescription.xml (FMI 2.0) is the one description of the variables; the
FMI 3.0 one is generated from it, so the two cannot drift apart (tests compare them through
fmpy's reader as well).
"""
from __future__ import annotations

import html
import re
import xml.etree.ElementTree as ET
from xml.sax.saxutils import quoteattr

LICENSE_TEXT = """MIT License

Copyright (c) the wmr-cosim authors

Permission is hereby granted, free of charge, to any person obtaining a copy of this software and
associated documentation files (the "Software"), to deal in the Software without restriction,
including without limitation the rights to use, copy, modify, merge, publish, distribute,
sublicense, and/or sell copies of the Software, and to permit persons to whom the Software is
furnished to do so, subject to the following conditions:

The above copyright notice and this permission notice shall be included in all copies or
substantial portions of the Software.

THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED, INCLUDING BUT
NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR PURPOSE AND
NONINFRINGEMENT. IN NO EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM,
DAMAGES OR OTHER LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM, OUT
OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE SOFTWARE.
"""

MODEL_SOURCES = ("model.c",)  # compiled with the FMI layer of the version (fmi2.c / fmi3.c)

_TOP = ("modelName", "description", "author", "version", "copyright", "license", "generationTool")


def stamp_generation_time(xml: str, when: str) -> str:
    """The FMI 2.0 description with generationDateAndTime="when" after generationTool."""
    out, n = re.subn(r'(\n(\s*)generationTool="[^"]*")', lambda m: f'{m.group(1)}\n{m.group(2)}'
                     f'generationDateAndTime="{when}"', xml, count=1)
    if n != 1:
        raise RuntimeError("modelDescription.xml has no generationTool attribute")
    return out


def _attrs(pairs) -> str:
    return " ".join(f"{k}={quoteattr(v)}" for k, v in pairs if v is not None)


def fmi3_model_description(xml: str, when: str) -> str:
    """The FMI 3.0 Co-Simulation description of the model the FMI 2.0 description `xml` describes."""
    root = ET.fromstring(xml)
    cs = root.find("CoSimulation")
    variables = root.findall("./ModelVariables/ScalarVariable")
    vr_of_index = {i + 1: v.get("valueReference") for i, v in enumerate(variables)}

    def vrs(deps: str | None) -> str | None:
        return None if deps is None else " ".join(vr_of_index[int(i)] for i in deps.split())

    head = [("fmiVersion", "3.0")] + [(k, root.get(k)) for k in _TOP[:2]] + [
        ("instantiationToken", root.get("guid"))] + [(k, root.get(k)) for k in _TOP[2:]] + [
        ("generationDateAndTime", when), ("variableNamingConvention", root.get("variableNamingConvention"))]
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', f"<fmiModelDescription\n  " + "\n  ".join(
        f"{k}={quoteattr(v)}" for k, v in head if v is not None) + ">", ""]
    lines.append("  <CoSimulation\n    " + "\n    ".join(f"{k}={quoteattr(v)}" for k, v in (
        ("modelIdentifier", cs.get("modelIdentifier")),
        ("canHandleVariableCommunicationStepSize", cs.get("canHandleVariableCommunicationStepSize")),
        ("canBeInstantiatedOnlyOncePerProcess", cs.get("canBeInstantiatedOnlyOncePerProcess")),
        ("canGetAndSetFMUState", cs.get("canGetAndSetFMUstate")),
        ("canSerializeFMUState", cs.get("canSerializeFMUstate")),
        ("providesDirectionalDerivatives", "false"),
        ("providesAdjointDerivatives", "false"),
        ("providesPerElementDependencies", "false"),
        ("maxOutputDerivativeOrder", "0"),
        ("providesIntermediateUpdate", "false"),
        ("mightReturnEarlyFromDoStep", "false"),
        ("canReturnEarlyAfterIntermediateUpdate", "false"),
        ("hasEventMode", "false"))) + "/>")
    lines.append("")
    lines.append("  <UnitDefinitions>")
    for u in root.findall("./UnitDefinitions/Unit"):
        base = u.find("BaseUnit")
        inner = f"<BaseUnit {_attrs(base.attrib.items())}/>" if base is not None else ""
        lines.append(f"    <Unit name={quoteattr(u.get('name'))}>{inner}</Unit>")
    lines.append("  </UnitDefinitions>")
    lines.append("")
    lines.append("  <LogCategories>")
    for c in root.findall("./LogCategories/Category"):
        lines.append(f"    <Category {_attrs(c.attrib.items())}/>")
    lines.append("  </LogCategories>")
    lines.append("")
    de = root.find("DefaultExperiment")
    if de is not None:
        lines += [f"  <DefaultExperiment {_attrs(de.attrib.items())}/>", ""]
    lines.append("  <ModelVariables>")
    for v in variables:
        real = v.find("Real")
        pairs = [(k, v.get(k)) for k in ("name", "valueReference", "causality", "variability", "initial",
                                         "description")]
        pairs += [(k, real.get(k)) for k in ("unit", "start", "min", "max")]
        lines.append(f"    <Float64 {_attrs(pairs)}/>")
    lines.append("  </ModelVariables>")
    lines.append("")
    lines.append("  <ModelStructure>")
    for u in root.findall("./ModelStructure/Outputs/Unknown"):
        lines.append(f"    <Output {_attrs([('valueReference', vr_of_index[int(u.get('index'))]), ('dependencies', vrs(u.get('dependencies')))])}/>")
    for u in root.findall("./ModelStructure/InitialUnknowns/Unknown"):
        lines.append(f"    <InitialUnknown {_attrs([('valueReference', vr_of_index[int(u.get('index'))]), ('dependencies', vrs(u.get('dependencies')))])}/>")
    lines.append("  </ModelStructure>")
    lines.append("")
    lines.append("</fmiModelDescription>")
    return "\n".join(lines) + "\n"


def build_description(model_identifier: str, layer: str, fmi_version: str) -> str:
    """sources/buildDescription.xml: one C99 source set, the model and the FMI layer, and libm."""
    files = "\n".join(f'      <SourceFile name="{n}"/>' for n in (*MODEL_SOURCES, layer))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="{model_identifier}" description="FMI {fmi_version} Co-Simulation: the model (model.c) over the FMI {fmi_version} layer ({layer}); the FMI headers come from the importer. Define FMI{fmi_version[0]}_FUNCTION_PREFIX to link it statically (every other extern symbol starts with {model_identifier}_).">
    <SourceFileSet language="C99">
{files}
      <IncludeDirectory name="."/>
    </SourceFileSet>
    <Library name="m" external="true" description="the C math library (-lm where it is a library of its own)"/>
  </BuildConfiguration>
</fmiBuildDescription>
"""


_EQUATIONS = """omega_R,L = (v +- R omega) / r                          wheel speeds
L_a di/dt = u - r_a i - k_b n_g omega_wheel              armature (L_a = 0: algebraic current)
tau_R,L   = n_g k_tau i_R,L                              wheel torques
m v'      = (tau_R + tau_L)/r - b_v v - f_v sign(v) - d_v sin t
J omega'  = R (tau_R - tau_L)/r - b_w omega - f_w sign(omega) - d_w cos t
x' = v cos(theta),  y' = v sin(theta),  theta' = omega"""

_FRICTION = """At v = 0, with F = (tau_R + tau_L)/r - d_v sin t the force on the robot at rest: while |F| &lt;= f_v
the robot sticks (v stays exactly 0; static friction takes up F); F &gt; f_v slides forward, F &lt; -f_v
backward. The same holds for omega with M = R (tau_R - tau_L)/r - d_w cos t and f_w."""

_NUMERICS = """Each communication step is cut into ceil(step / h_max) equal substeps, each one classical RK4
step in the friction modes of its start. Where v or omega reaches 0, or a stuck speed breaks away,
inside a substep, the substep is cut at that instant (located to 1e-12 of the substep), the speed
is set to exactly 0 and the rest is integrated in the new mode. The scheme stays fourth order
through reversals: against a reference that locates the reversals itself, the normalised error is
about 1e-9 at the default h_max = 1 ms. Inputs are held over a step (no interpolation)."""


def documentation_html(xml: str, fmi_version: str) -> str:
    """documentation/index.html of the FMU: what it is, its equations, and every variable."""
    root = ET.fromstring(xml)
    esc = html.escape
    rows = []
    for v in root.findall("./ModelVariables/ScalarVariable"):
        real = v.find("Real")
        rng = []
        if real.get("min") is not None:
            rng.append(f"&ge; {esc(real.get('min'))}")
        if real.get("max") is not None:
            rng.append(f"&le; {esc(real.get('max'))}")
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in (
            f"<code>{esc(v.get('name'))}</code>", esc(v.get("valueReference")), esc(v.get("causality")),
            esc(v.get("variability")), esc(real.get("unit") or "1"), esc(real.get("start") or ""),
            ", ".join(rng), esc(v.get("description") or ""))) + "</tr>")
    name = esc(root.get("modelName"))
    layer = "fmi2.c" if fmi_version.startswith("2") else "fmi3.c"
    return f"""<!DOCTYPE html>
<html lang="en">
<head><meta charset="utf-8"><title>{name} (FMI {esc(fmi_version)})</title>
<style>body{{font-family:sans-serif;max-width:72em;margin:1em auto}}td,th{{border-bottom:1px solid #ccc;padding:2px 6px;text-align:left;vertical-align:top}}table{{border-collapse:collapse}}pre{{background:#f4f4f4;padding:6px}}</style>
</head>
<body>
<h1>{name} {esc(root.get('version') or '')}: FMI {esc(fmi_version)} Co-Simulation</h1>
<p>{esc(root.get('description') or '')}</p>
<p>{esc(root.get('copyright') or '')}. Licence: {esc(root.get('license') or '')}. Generated by
{esc(root.get('generationTool') or '')}.</p>
<h2>Model</h2>
<pre>{esc(_EQUATIONS)}</pre>
<h3>Friction at v = 0 and omega = 0 (stick-slip)</h3>
<p>{_FRICTION}</p>
<h3>Numerics</h3>
<p>{esc(_NUMERICS)}</p>
<h2>Using it</h2>
<p>Set the parameters (and the initial state x0 ... omega0) before the end of initialization; then,
each communication step, set the motor voltages <code>u_R</code>, <code>u_L</code> and step. Only the
parameters of variability <em>tunable</em> may change between steps. The FMU state can be saved,
restored and serialized. With <code>L_a = 0</code> (the default) the currents <code>i_R</code>,
<code>i_L</code> follow the voltages at once (direct feedthrough from <code>u_R</code>,
<code>u_L</code>); every other output depends only on the state.</p>
<p>Sources: <code>sources/</code> (<code>model.c</code>, <code>{layer}</code>, <code>model.h</code>,
<code>config.h</code>; <code>sources/buildDescription.xml</code>); the FMI headers come from the
importer. Binaries are built with <code>-ffp-contract=off</code> (no fused multiply-add): every
x86-64 binary of these sources computes the same doubles.</p>
<h2>Variables</h2>
<table>
<tr><th>name</th><th>value reference</th><th>causality</th><th>variability</th><th>unit</th><th>start</th><th>range</th><th>description</th></tr>
{chr(10).join(rows)}
</table>
</body>
</html>
"""
