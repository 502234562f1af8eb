"""``companion synthesize``: certificate table / JSON, d_p from CSV, plan output, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from companion.cli import main
from companion.control.profile import DisturbanceProfile


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["synthesize", "--filter", "causal", "--actuator-tau-s", "0", *argv])  # the paper's configuration
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def class3_json() -> dict:
    # GIVEN the paper's configuration (causal filter, bare double integrator) with a class-3 box, as a real process
    proc = subprocess.run([sys.executable, "-m", "companion.cli", "synthesize", "--box-class", "3", "--json",
                           "--filter", "causal", "--actuator-tau-s", "0"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_json_certificate_from_a_real_process(class3_json):
    c = class3_json
    assert c["passed"] is True and c["failures"] == []
    assert c["filter_kind"] == "causal" and c["taps"] == 40
    assert c["gamma"] <= 1.25 and c["in_band_max_abs_e"] <= 0.05 and c["predicted_ratio"] <= 0.05
    assert c["e_at_minus_one"] == pytest.approx(1.0, abs=1e-8)


def test_csv_disturbance_gives_the_same_certificate_as_the_box_class(tmp_path, capsys, class3_json):
    # GIVEN the class-3 profile written as a CSV with a header and a time column
    d_p = DisturbanceProfile().box_force_n(0.3, n_samples=1100)
    path = tmp_path / "dp.csv"
    path.write_text("time_s,d_p_n\n" + "".join(f"{0.01 * k!r},{v!r}\n" for k, v in enumerate(d_p.tolist())))
    # WHEN synthesised from the file
    rc, out, _ = run_cli(capsys, "--dp-csv", str(path), "--json")
    # THEN the certificate is the box class's
    assert rc == 0
    c = json.loads(out)
    for key in ("e_p_norm_m", "gamma", "in_band_max_abs_e", "predicted_ratio", "band_high_hz"):
        assert c[key] == pytest.approx(class3_json[key], rel=1e-9, abs=1e-12)


def test_table_and_plan_file_for_a_lookahead_filter(tmp_path, capsys):
    out_file = tmp_path / "plans" / "plan.json"
    rc, out, _ = run_cli(capsys, "--filter", "lookahead", "--taps", "20", "--out", str(out_file))
    assert rc == 0
    assert "lookahead FIR, 20 taps, look-ahead 10 samples" in out
    assert "result: PASS" in out and "E(-1)" in out and "gamma < 1 cannot hold" in out
    plan = json.loads(out_file.read_text())
    assert plan["first_step"] == -10
    assert plan["certificate"]["passed"] is True
    # the plan covers d_p (1100 samples) plus the 15 s tail plus the look-ahead
    assert len(plan["d_f_n"]) == 1100 + 1500 + 10
    assert np.isfinite(plan["d_f_n"]).all()


def test_a_failing_certificate_exits_one_and_says_why(capsys):
    # GIVEN a filter too short to invert the loop
    rc, out, _ = run_cli(capsys, "--taps", "2")
    # THEN the table is printed, with FAIL and the failed checks, and the exit code is 1
    assert rc == 1
    assert "result: FAIL" in out and "in-band max |E|" in out


@pytest.mark.parametrize("content,match", [
    (None, "cannot read"),
    ("time_s,d_p_n\n0.0,0\n0.02,-1\n0.04,-2\n", "spaced by Ts"),
    ("0\n-1\nabc\n", "not a number"),
    ("0,1,2\n1,2,3\n", "expected 1 column"),
    ("0\n0\n0\n", "identically zero"),
])
def test_bad_csv_is_one_clear_error_line(tmp_path, capsys, content, match):
    path = tmp_path / "dp.csv"
    if content is not None:
        path.write_text(content)
    rc, out, err = run_cli(capsys, "--dp-csv", str(path))
    assert rc == 1 and out == ""
    assert err.startswith("error: ") and match in err and err.count("\n") == 1


@pytest.mark.parametrize("argv,match", [
    (["--taps", "1"], "taps"),
    (["--mass-kg", "-1"], "mass"),
    (["--actuator-tau-s", "5"], "actuator"),
    (["--filter", "causal", "--lookahead-steps", "3"], "causal"),
    (["--duration-s", "1e9"], "duration"),
    (["--transient-s", "0"], "transient_s"),
    (["--release-after-s", "nan"], "release-after-s"),
])
def test_bad_settings_are_one_clear_error_line(capsys, argv, match):
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 1
    assert err.startswith("error: ") and match in err and err.count("\n") == 1


def test_box_class_and_csv_are_exclusive(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["synthesize", "--box-class", "3", "--dp-csv", "x.csv"])
    assert exc.value.code == 2
    assert "not allowed with" in capsys.readouterr().err
