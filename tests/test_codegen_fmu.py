"""The generated FMI 2.0 co-simulation FMU: fmpy validates it and, in closed loop with the plant,
it equals the Python controller to 1e-9 (it runs the generated double C, so in practice exactly)."""

from __future__ import annotations

import numpy as np
import pytest
from test_codegen_cases import all_cases, closed_loop, demo_cases

from pidplus.codegen import generate
from pidplus.codegen._build import compiler

fmpy = pytest.importorskip("fmpy", reason="fmpy (PyPI) is needed to validate and run the FMU")
pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler (cc/gcc) for the FMU binary")

from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402


class FMUController:
    """An extracted FMU driven through fmpy with the step/reset/set_manual calling convention."""

    def __init__(self, path, tmp):
        self.md = read_model_description(str(path))
        self.dir = extract(str(path), unzipdir=str(tmp))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.fmu = None
        self.dt = float(self.md.defaultExperiment.stepSize)

    def reset(self):
        if self.fmu is not None:
            self.fmu.terminate()
            self.fmu.freeInstance()
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.dir,
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="c")
        self.fmu.instantiate()
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()
        self.t = 0.0
        self.fmu.setBoolean([0], [False])

    def set_manual(self, u, *, bypass_rate=False):
        self.fmu.setReal([self.vr["u_manual"]], [u])
        self.fmu.setBoolean([self.vr["manual"], self.vr["bypass_rate"]], [True, bypass_rate])

    def set_auto(self):
        self.fmu.setBoolean([self.vr["manual"], self.vr["bypass_rate"]], [False, False])

    def step(self, r, y):
        self.fmu.setReal([self.vr["r"], self.vr["y"]], [r, y])
        self.fmu.doStep(currentCommunicationPoint=self.t, communicationStepSize=self.dt)
        self.t += self.dt
        return self.fmu.getReal([self.vr["u"]])[0]

    def close(self):
        if self.fmu is not None:
            self.fmu.terminate()
            self.fmu.freeInstance()
            self.fmu = None


CASES = demo_cases() + [c for c in all_cases() if c.name in ("lq-n2m2d1", "place-n3m2d1", "riccati-n1m1d1")]


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    out = {}
    for case in CASES:
        d = tmp_path_factory.mktemp(case.name.replace("+", "p"))
        (path,) = generate(case.ctrl, "fmu", d, name="ctl_" + case.name.replace("-", "_").replace("+", "p"))
        out[case.name] = (path, d)
    return out


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_fmu_validates_and_equals_python_in_closed_loop(fmus, case, tmp_path):
    path, _ = fmus[case.name]
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path), validate=True)
    names = {v.name: v for v in md.modelVariables}
    assert names["r"].causality == "input" and names["y"].causality == "input"
    assert names["u"].causality == "output" and names["u_max"].causality == "parameter"
    assert float(md.defaultExperiment.stepSize) == case.ctrl.dt
    fc = FMUController(path, tmp_path / "x")
    try:
        y_py, u_py = closed_loop(case, case.ctrl)
        y_f, u_f = closed_loop(case, fc)
    finally:
        fc.close()
    np.testing.assert_allclose(u_f, u_py, rtol=1e-9, atol=1e-9 * np.max(np.abs(u_py)))
    np.testing.assert_allclose(y_f, y_py, rtol=1e-9, atol=1e-9 * np.max(np.abs(y_py)))
