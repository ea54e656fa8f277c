"""The control sample as one compiled call (controllers/guidance_compiled.py)
against the same layers called one by one, on the physics plant.

Each case flies twice from the same state, once with the compiled sample and
once without it (``CompiledSample.create`` returning None); the runs must
agree bit for bit in every logged array, every event and the escape layer's
record. Between them the cases take every branch the compiled call reports:
answers DAQP settles and ones it leaves to the rest of the QP (the
sampled-data certificate), stall candidates and the detection that follows,
commands within rounding of a barrier row, and new points of the flown path.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import osqp as osqp_module
import pytest

from controllers import guidance_compiled
from controllers.guidance_compiled import (
    COMMAND_PENDING,
    MOVED,
    QP_PENDING,
    STALL,
    CompiledSample,
)
from mjsim.physics import PhysicsOptions, run_physics
from mjsim.scenario import load_scenario

pytestmark = pytest.mark.skipif(guidance_compiled.compiled_sample is None,
                                reason="numba (or DAQP's C API) is not installed")

STALLING = "tests/data/seed1-0008.toml"
"""A campaign scenario (seed 1, index 8) whose formation stalls at 4.95 s in physics."""


def _counted(monkeypatch: pytest.MonkeyPatch, codes: Counter) -> None:
    real = guidance_compiled.compiled_sample

    def sample(*args):
        code = real(*args)
        codes["calls"] += 1
        for name, bit in (("qp", QP_PENDING), ("stall", STALL), ("command", COMMAND_PENDING),
                          ("moved", MOVED)):
            codes[name] += bool(code & bit)
        return code
    monkeypatch.setattr(guidance_compiled, "compiled_sample", sample)


def _assert_same_run(a, b) -> None:
    for name in ("t", "p", "u", "h_obstacle", "h_shape", "slack", "qp_fallback"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert sorted(a.extra) == sorted(b.extra)
    for key in a.extra:
        np.testing.assert_array_equal(np.asarray(a.extra[key]), np.asarray(b.extra[key]),
                                      err_msg=key)
    assert a.events == b.events


def test_compiled_sample_flies_the_run_of_the_layers_one_by_one(
        monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> None:
    total: Counter = Counter()
    for path, duration in ((None, 12.0), (STALLING, 7.0)):
        scenario = load_scenario(None if path is None else request.config.rootpath / path)
        # The samples in Python, each through CompiledSample.step (the "fused"
        # loop's calls are held to this loop in tests/test_fused_sample.py).
        options = PhysicsOptions(duration=duration, record_state=False, period_loop="callback")
        codes: Counter = Counter()
        with monkeypatch.context() as mp:
            _counted(mp, codes)
            compiled = run_physics(scenario, options)
        with monkeypatch.context() as mp:
            mp.setattr(CompiledSample, "create", classmethod(lambda cls, *args: None))
            layered = run_physics(scenario, options)
        _assert_same_run(compiled, layered)
        # Every sample but the first (and those of a back-out) is one compiled call.
        assert codes["calls"] >= 0.9 * compiled.t.size, (path, codes)
        assert codes["moved"] > 10
        if path is not None:  # the formation stalls and the layer replans
            assert codes["stall"] > 0 and compiled.extra["escape_detections_s"].size > 0
        total += codes
    # Between them the runs took each branch of the compiled call.
    assert all(total[name] > 0 for name in ("qp", "stall", "command", "moved")), total


def test_a_fallback_through_the_compiled_sample_hovers_as_the_layers_do(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Samples 100-104 of the paper run fall back to u = 0 (DAQP's and OSQP's
    answers refused), on both paths: the compiled call reports the QP pending
    (the sampled-data certificate's skip test is made to fail on every step,
    so every answer goes to the rest of CbfQp.solve), and the run must hover
    on those samples, hold the integral, and agree with the layered run."""
    from controllers.cbf_qp import CbfQp
    from controllers.osqp_session import OsqpSession, OsqpSolution
    from controllers.qp_solvers import DaqpSolver, QpSolution

    sample = {"k": -1}
    real_finish_c, real_osqp, real_init = DaqpSolver.finish_c, OsqpSession.solve, CbfQp.__init__

    def init(self, *args, **kwargs):  # the skip test never passes: every step is certified
        real_init(self, *args, **kwargs)
        if self._step_context is not None:
            self._skip_test[1] = 1e9

    def finish_c(self, A, *args, **kwargs):
        if 100 <= sample["k"] <= 104:
            return QpSolution(None, np.full(A.shape[0], np.nan), "cycling (daqp)", 3)
        return real_finish_c(self, A, *args, **kwargs)

    def osqp(self, eps=None, max_iter=None):
        solution = real_osqp(self, eps, max_iter)
        if 100 <= sample["k"] <= 104:  # OSQP's answer, reported as not converged
            return OsqpSolution(int(osqp_module.SolverStatus.OSQP_MAX_ITER_REACHED),
                                "maximum iterations reached", 25, np.full(10, np.nan),
                                np.full(solution.y.shape, np.nan))
        return solution

    monkeypatch.setattr(CbfQp, "__init__", init)
    monkeypatch.setattr(DaqpSolver, "finish_c", finish_c)
    monkeypatch.setattr(OsqpSession, "solve", osqp)

    def run(compiled: bool, codes: Counter):
        import controllers.guidance_input as gi
        real_step = gi.GuidanceInput.step

        def counted(self, *args):
            sample["k"] += 1
            return real_step(self, *args)
        sample["k"] = -1
        with monkeypatch.context() as mp:
            mp.setattr(gi.GuidanceInput, "step", counted)
            if compiled:
                _counted(mp, codes)
            else:
                mp.setattr(CompiledSample, "create", classmethod(lambda cls, *args: None))
            return run_physics(load_scenario(), PhysicsOptions(duration=2.0,
                                                               record_state=False,
                                                               period_loop="callback"))

    codes: Counter = Counter()
    compiled, layered = run(True, codes), run(False, Counter())
    _assert_same_run(compiled, layered)
    assert codes["calls"] > 150 and codes["qp"] == codes["calls"]  # every step pending
    assert np.flatnonzero(compiled.qp_fallback).tolist() == [100, 101, 102, 103, 104]
    np.testing.assert_array_equal(compiled.extra["v_cmd"][100:105], 0.0)
    assert np.abs(compiled.extra["v_cmd"][105] - compiled.u[105]).max() > 0  # the integral resumes
