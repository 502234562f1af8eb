"""The planner process of ``companion fly --dob idob``: programmes solved before take-off
(``companion.idob.presynthesise``), and plans sent to the flight process light."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.control import synthesis
from companion.control.pipeline import config_for_mode
from companion.idob import plan_from_frames, presynthesise


@pytest.fixture(scope="module")
def predictor(shipped_predictor):
    return shipped_predictor


@pytest.fixture
def solves(monkeypatch):
    """Count the linear programmes solved, on an empty per-process memo."""
    calls = []
    solve = synthesis._solve_on_grid

    def counted(*args, **kwargs):
        calls.append(1)
        return solve(*args, **kwargs)

    monkeypatch.setattr(synthesis, "_SOLVED", type(synthesis._SOLVED)())
    monkeypatch.setattr(synthesis, "_solve_on_grid", counted)
    return calls


def test_after_presynthesis_no_class_solves_a_programme(predictor, solves):
    # GIVEN the planner's predictor and a flight's settings (cdob's loop, look-ahead filter, d_out)
    from models.training.boxes import render_box

    kw = dict(pipeline_config=config_for_mode("cdob"), carry_s=10.0, force_class=None, min_confidence=0.0,
              filter_kind="lookahead", disturbance="dout")
    # WHEN it pre-synthesises before take-off
    spent_s = presynthesise(predictor, **kw)
    before = len(solves)
    # THEN it solved the programme (at least once) and says how long it took
    assert before >= 1 and spent_s > 0.0
    # AND a capture of a box of any class then plans a certified feed-forward without solving one
    for k in predictor.classes:
        plan = plan_from_frames([render_box(k, seed=3)], source=f"class {k}", predictor=predictor,
                                **{**kw, "force_class": k})
        assert plan.feedforward is not None and plan.summary["certificate"]["passed"], plan.reason
    assert len(solves) == before


def test_presynthesis_rejects_unknown_settings(predictor):
    with pytest.raises(TypeError, match="unexpected keyword"):
        presynthesise(predictor, pipeline_config=config_for_mode("cdob"), taps=12)


def test_a_failed_presynthesis_does_not_refuse_the_flight(caplog):
    # GIVEN a real planner process and settings its programmes cannot be solved for
    import logging

    from companion.idob import PlanWorker

    worker = PlanWorker(None, 10.0)
    try:
        # WHEN it is warmed before take-off
        with caplog.at_level(logging.WARNING, logger="companion.idob"):
            worker.warm(pipeline_config=config_for_mode("cdob"), carry_s=10.0, filter_kind="bogus")
    finally:
        worker.close()
    # THEN the warm-up returns (the capture will synthesise and fall back) and says why
    assert any("pre-synthesis failed" in r.getMessage() and "bogus" in r.getMessage() for r in caplog.records)


def test_the_flight_process_gets_a_light_plan_and_never_imports_the_synthesis_stack():
    # GIVEN a fresh flight process with a real planner process, warmed as `companion fly` warms it
    import subprocess
    import sys

    code = """
import asyncio, sys
from pathlib import Path
from companion.control.pipeline import config_for_mode
from companion.idob import PlanWorker, robust_feedforward
cfg = config_for_mode("idob")
kw = dict(pipeline_config=cfg, carry_s=10.0, force_class=None, min_confidence=None, filter_kind="lookahead",
          disturbance="dout")
worker = PlanWorker(None, 10.0)
try:
    worker.warm(**kw)
    plan, kernels = asyncio.run(worker.plan([sys.argv[1]], None, sys.argv[2], robust=True, **kw))
finally:
    worker.close()
ff = robust_feedforward(plan.feedforward, cfg, kernels=kernels)
values = [ff.value(g, None) for g in range(-40, 5)]
print(type(plan.feedforward.plan).__name__, plan.summary["predicted_class"], kernels is not None,
      all(v == 0.0 for v in values), ",".join(m for m in ("control", "slycot", "scipy.signal", "torch") if m in sys.modules) or "-")
"""
    photo = str(Path(__file__).resolve().parents[2] / "docs" / "demo" / "box.png")
    out = subprocess.run([sys.executable, "-c", code, photo, "/tmp"], capture_output=True, text=True, check=True)
    kind, k, has_kernels, waits, loaded = out.stdout.split()
    # WHEN the box is captured and the robust feed-forward built THEN the plan came as its sequences
    # with the robust layer's kernels, the feed-forward waits for the onset (zeros before it), and
    # the flight process loaded neither python-control, slycot, scipy.signal nor PyTorch
    assert (kind, k, has_kernels, waits) == ("PlanSequence", "5", "True", "True")
    assert loaded == "-", loaded
