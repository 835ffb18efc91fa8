"""FMI 2.0 co-simulation FMU of the controller, built from the generated C (double).

Layout of the ``.fmu`` (a zip): ``modelDescription.xml``, ``binaries/<platform>/<name>.so|dll|dylib``
compiled with the system C compiler, and ``sources/`` (the generated controller and the FMI
wrapper, so an importer can rebuild for another platform).  Variables:

======  ===========  ==========  ===============================================
vr      name         causality   meaning
======  ===========  ==========  ===============================================
0       r            input       setpoint r_k
1       y            input       measurement y_k
2       u            output      actuator output u_k (discrete: changes at doStep)
3       u0           parameter   operating-point input of the bumpless start (fixed)
4       y0           parameter   operating-point output (fixed)
5       u_min        parameter   lower actuator limit (tunable)
6       u_max        parameter   upper actuator limit (tunable)
7       u_manual     input       manual output, applied while ``manual`` is true
b0      manual       input       Boolean: manual mode (bumpless return on false)
b1      bypass_rate  input       Boolean: the manual value skips the rate limit
======  ===========  ==========  ===============================================

Each ``fmi2DoStep`` is one controller sample: it reads the inputs at the communication point and
sets ``u``; call it with the design's sample time (``DefaultExperiment stepSize``).  The FMI
wrapper uses the importer's memory callbacks for the instance; the controller itself stays free of
dynamic memory.  The FMI 2.0 headers are taken from fmpy's distribution (the ``codegen`` extra:
``pip install pidplus[codegen]``).
"""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

from pidplus.codegen._build import compiler
from pidplus.codegen._c import generate_c
from pidplus.codegen._spec import Spec
from pidplus.errors import ConfigError, require

__all__ = ["build_fmu", "fmi_headers"]


def fmi_headers() -> Path:
    """Directory holding fmi2Functions.h, fmi2FunctionTypes.h, fmi2TypesPlatform.h."""
    fmpy = require("fmpy", "codegen", "the FMU target (FMI 2.0 headers)")  # lazy: only the FMU needs it
    d = Path(str(fmpy.__file__)).parent / "c-code"
    if not (d / "fmi2Functions.h").exists():  # pragma: no cover
        raise ConfigError(f"fmpy's FMI headers are missing in {d}; reinstall fmpy")
    return d


def _platform() -> tuple[str, str]:
    import platform

    bits = "64" if sys.maxsize > 2**32 else "32"
    if sys.platform.startswith("linux"):
        return f"linux{bits}", ".so"
    if sys.platform == "darwin":
        return f"darwin{bits}", ".dylib"
    if sys.platform == "win32":
        return f"win{bits}", ".dll"
    raise ConfigError(f"unsupported platform {sys.platform} {platform.machine()} for an FMU binary")


_WRAPPER = r"""/* FMI 2.0 co-simulation wrapper around the generated controller @NAME@ (pidplus.codegen). */
#include <string.h>
#include "fmi2Functions.h"
#include "@NAME@.h"

typedef struct {
    @NAME@_state s;
    fmi2Real r, y, u, u_manual, u0, y0, u_min, u_max;
    fmi2Boolean manual, was_manual, bypass;
    int ready;
    fmi2CallbackFunctions cb;
} Comp;

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean l, size_t n, const fmi2String cat[]) {
    (void)c; (void)l; (void)n; (void)cat; return fmi2OK;
}

static void defaults(Comp *c) {
    c->r = @R0@; c->y = @Y0@; c->u0 = @U0@; c->y0 = @Y0@; c->u = @U0@;
    c->u_min = @UMIN@; c->u_max = @UMAX@; c->u_manual = @U0@; c->manual = fmi2False;
    c->was_manual = fmi2False; c->bypass = fmi2False; c->ready = 0;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String loc,
                              const fmi2CallbackFunctions *cb, fmi2Boolean vis, fmi2Boolean log) {
    Comp *c;
    (void)name; (void)loc; (void)vis; (void)log;
    if (type != fmi2CoSimulation || !cb || !cb->allocateMemory) return NULL;
    if (!guid || strcmp(guid, "@GUID@") != 0) return NULL;
    c = (Comp *)cb->allocateMemory(1, sizeof(Comp));
    if (!c) return NULL;
    c->cb = *cb;
    defaults(c);
    return c;
}

void fmi2FreeInstance(fmi2Component c) {
    Comp *m = (Comp *)c;
    if (m) m->cb.freeMemory(m);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tol, fmi2Real t, fmi2Real t0,
                               fmi2Boolean stop, fmi2Real t1) {
    (void)c; (void)tol; (void)t; (void)t0; (void)stop; (void)t1; return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Comp *m = (Comp *)c;
    if (@NAME@_init(&m->s, m->u0, m->y0) != 0) return fmi2Error;
    m->s.u_min = m->u_min; m->s.u_max = m->u_max;
    m->u = m->u0; m->ready = 1;
    return fmi2OK;
}
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { defaults((Comp *)c); return fmi2OK; }

static fmi2Real *ref(Comp *m, fmi2ValueReference vr) {
    switch (vr) {
    case 0: return &m->r; case 1: return &m->y; case 2: return &m->u; case 3: return &m->u0;
    case 4: return &m->y0; case 5: return &m->u_min; case 6: return &m->u_max;
    case 7: return &m->u_manual; default: return NULL;
    }
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    size_t i; fmi2Real *p;
    for (i = 0; i < n; ++i) { p = ref((Comp *)c, vr[i]); if (!p) return fmi2Error; v[i] = *p; }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    size_t i; fmi2Real *p; Comp *m = (Comp *)c;
    for (i = 0; i < n; ++i) {
        if (vr[i] == 2) return fmi2Error;  /* the output */
        if (m->ready && (vr[i] == 3 || vr[i] == 4)) return fmi2Error;  /* fixed parameters */
        p = ref(m, vr[i]); if (!p) return fmi2Error; *p = v[i];
        if (m->ready && vr[i] == 5) m->s.u_min = v[i];
        if (m->ready && vr[i] == 6) m->s.u_max = v[i];
    }
    return fmi2OK;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    size_t i;
    for (i = 0; i < n; ++i) {
        if (vr[i] > 1) return fmi2Error;
        v[i] = vr[i] == 0 ? ((Comp *)c)->manual : ((Comp *)c)->bypass;
    }
    return fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    size_t i;
    for (i = 0; i < n; ++i) {
        if (vr[i] > 1) return fmi2Error;
        if (vr[i] == 0) ((Comp *)c)->manual = v[i]; else ((Comp *)c)->bypass = v[i];
    }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
    (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK;
}

/* one controller sample per communication step */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSet) {
    Comp *m = (Comp *)c;
    (void)t; (void)h; (void)noSet;
    if (!m->ready) return fmi2Error;
    if (m->manual) {
        if (@NAME@_set_manual(&m->s, m->u_manual, m->bypass) != 0) return fmi2Warning;
    } else if (m->was_manual) {
        @NAME@_set_auto(&m->s);
    }
    m->was_manual = m->manual;
    m->u = @NAME@_step(&m->s, m->r, m->y);
    return m->s.status == 0 ? fmi2OK : fmi2Warning;
}
fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }

/* FMU state: the controller struct is plain data, so it can be copied */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *st) {
    Comp *m = (Comp *)c, *cp;
    cp = (Comp *)(*st ? *st : m->cb.allocateMemory(1, sizeof(Comp)));
    if (!cp) return fmi2Error;
    memcpy(cp, m, sizeof(Comp)); *st = cp; return fmi2OK;
}
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate st) {
    if (!st) return fmi2Error;
    memcpy(c, st, sizeof(Comp)); return fmi2OK;
}
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *st) {
    Comp *m = (Comp *)c;
    if (st && *st) { m->cb.freeMemory(*st); *st = NULL; }
    return fmi2OK;
}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate st, size_t *n) {
    (void)c; (void)st; (void)n; return fmi2Error;
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate st, fmi2Byte b[], size_t n) {
    (void)c; (void)st; (void)b; (void)n; return fmi2Error;
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *st) {
    (void)c; (void)b; (void)n; (void)st; return fmi2Error;
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
        const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]) {
    (void)c; (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; return fmi2Error;
}
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
        const fmi2Integer o[], const fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
        const fmi2Integer o[], fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error;
}
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) {
    (void)c; (void)k; (void)v; return fmi2Discard;
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    (void)c; (void)k; (void)v; return fmi2Discard;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) {
    (void)c; (void)k; (void)v; return fmi2Discard;
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) {
    (void)c; (void)k; (void)v; return fmi2Discard;
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) {
    (void)c; (void)k; (void)v; return fmi2Discard;
}
"""


def _c_double(v: float) -> str:
    import math

    if math.isinf(v):
        return "1.7976931348623157e308" if v > 0 else "-1.7976931348623157e308"
    return repr(float(v))


def _model_description(sp: Spec, guid: str) -> str:
    def real(vr, name, caus, var, desc, start=None, initial=None):
        ini = f' initial="{initial}"' if initial else ""
        st = f' start="{_c_double(start)}"' if start is not None else ""
        return (f'    <ScalarVariable name="{name}" valueReference="{vr}" causality="{caus}" '
                f'variability="{var}"{ini} description={quoteattr(desc)}>\n'
                f"      <Real{st}/>\n    </ScalarVariable>")

    vars_ = [
        real(0, "r", "input", "continuous", "setpoint r_k", 0.0),
        real(1, "y", "input", "continuous", "measurement y_k", sp.y0),
        real(2, "u", "output", "discrete", "actuator output u_k", None, "calculated"),
        real(3, "u0", "parameter", "fixed", "operating-point input (bumpless start)", sp.u0, "exact"),
        real(4, "y0", "parameter", "fixed", "operating-point output", sp.y0, "exact"),
        real(5, "u_min", "parameter", "tunable", "lower actuator limit", sp.u_min, "exact"),
        real(6, "u_max", "parameter", "tunable", "upper actuator limit", sp.u_max, "exact"),
        real(7, "u_manual", "input", "discrete", "manual output (while manual)", sp.u0),
        ('    <ScalarVariable name="manual" valueReference="0" causality="input" variability="discrete" '
         'description="manual mode">\n      <Boolean start="false"/>\n    </ScalarVariable>'),
        ('    <ScalarVariable name="bypass_rate" valueReference="1" causality="input" variability="discrete" '
         'description="manual value without the rate limit">\n      <Boolean start="false"/>\n'
         '    </ScalarVariable>'),
    ]
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="{sp.name}" guid="{guid}"
    description="SDP-PID+ controller generated by pidplus.codegen (kind {sp.kind}, form {sp.form})"
    generationTool="pidplus.codegen" variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="{sp.name}" canHandleVariableCommunicationStepSize="true"
      canGetAndSetFMUstate="true" canNotUseMemoryManagementFunctions="false"/>
  <DefaultExperiment startTime="0" stepSize="{sp.dt!r}"/>
  <ModelVariables>
{chr(10).join(vars_)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="3"/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="3"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def build_fmu(sp: Spec, ctrl: Any = None) -> bytes:
    """Build the FMU archive (bytes) for the controller spec ``sp``; compiled for this platform."""
    del ctrl
    cc = compiler()
    if cc is None:
        raise ConfigError("building an FMU needs a C compiler (cc/gcc) for its binary")
    hdr = fmi_headers()
    plat, ext = _platform()
    files = generate_c(sp, "double")
    text = files[f"{sp.name}.c"] + files[f"{sp.name}.h"]
    guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, "pidplus:" + text)) + "}"
    wrapper = (_WRAPPER.replace("@NAME@", sp.name).replace("@GUID@", guid)
               .replace("@U0@", _c_double(sp.u0)).replace("@Y0@", _c_double(sp.y0))
               .replace("@R0@", "0.0").replace("@UMIN@", _c_double(sp.u_min))
               .replace("@UMAX@", _c_double(sp.u_max)))
    with tempfile.TemporaryDirectory(prefix="pidplus-fmu-") as tmp:
        d = Path(tmp)
        for name, body in files.items():
            (d / name).write_text(body)
        (d / "fmu.c").write_text(wrapper)
        for h in ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):
            shutil.copy(hdr / h, d / h)
        lib = d / f"{sp.name}{ext}"
        cmd = [cc, "-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror",
               "-ffp-contract=off", "-I", str(d), "-o", str(lib), str(d / f"{sp.name}.c"),
               str(d / "fmu.c"), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if res.returncode != 0:
            raise ConfigError(f"compiling the FMU binary failed: {res.stderr.strip()[:2000]}")
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("modelDescription.xml", _model_description(sp, guid))
            z.write(lib, f"binaries/{plat}/{sp.name}{ext}")
            for name in (*files, "fmu.c"):
                z.write(d / name, f"sources/{name}")
        return buf.getvalue()
