"""Campaigns: identical flights whatever the engine and worker count; files and summaries; replay."""

from __future__ import annotations

import json
import math

import pytest

from lab.campaign import CampaignSettings, replay_sample, run_campaign, summarise, thrust_noise_pct

FIGURES = ("crashed", "min_z_m", "box_induced_peak_m", "peak_err_m", "thrust_noise_pct", "world", "seed")


def _run(tmp_path, name, **kw):
    s = CampaignSettings(out_dir=tmp_path / name, n=3, seed=11, modes=("cdob", "idob"), progress=False,
                         figures=False, **kw)
    return run_campaign(s)


def _figures(doc):
    return [(f["mode"], f["sample"], *(json.dumps(f[k], sort_keys=True) for k in FIGURES)) for f in doc["flights"]]


def _run_cli_ray(tmp_path, name):
    """The same campaign through ``companion campaign --engine ray`` in its own process (Ray starts
    and stops a local instance, with its own signal handlers and child processes: kept out of the
    test process)."""
    import subprocess
    import sys

    out = tmp_path / name
    proc = subprocess.run([sys.executable, "-m", "companion.cli", "campaign", "--out", str(out), "--n", "3",
                           "--seed", "11", "--modes", "cdob,idob", "--workers", "2", "--engine", "ray",
                           "--no-progress", "--no-figures"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "campaign.json").read_text())


def test_same_seed_gives_identical_flights_on_one_worker_two_workers_and_ray(tmp_path):
    # GIVEN the same campaign seed
    pytest.importorskip("ray")
    one = _run(tmp_path, "one", workers=1)
    two = _run(tmp_path, "two", workers=2)
    ray_two = _run_cli_ray(tmp_path, "ray")
    # THEN every flight figure is identical whatever the engine and worker count
    assert len(one["flights"]) == 6
    assert _figures(one) == _figures(two) == _figures(ray_two)
    # AND the files hold the documented sections and per-flight world records
    doc = json.loads((tmp_path / "one" / "campaign.json").read_text())
    assert {"settings", "world", "flights", "summary", "paired", "elapsed_s", "flights_per_s"} <= set(doc)
    w = doc["flights"][0]["world"]
    assert {"box_class", "predicted_class", "box_mass_kg", "onset_delay_s", "release_delay_s", "transient_s", "shape",
            "missed_grasp", "mass_scale", "thrust_scale", "motor_time_constant_s", "noise_scale", "gust_peak_m_s",
            "gust_duration_s"} <= set(w)
    assert set(doc["summary"]["cdob"]["box_induced_peak_m"]) == {"median", "p90", "p99", "max"}
    assert doc["paired"]["cdob"]["ratio_median"] == 1.0 and doc["paired"]["cdob"]["worse_fraction"] == 0.0
    assert (tmp_path / "one" / "report.md").read_text().startswith("# Campaign")


def test_a_missed_grasp_leaves_the_feedback_loop_without_box_induced_error(tmp_path):
    # GIVEN a world where the gripper always misses
    world = tmp_path / "missed.toml"
    world.write_text("[payload]\nmissed_grasp_probability = 1.0\n")
    doc = run_campaign(CampaignSettings(out_dir=tmp_path / "m", n=1, seed=2, modes=("cdob", "idob-scheduled", "idob"),
                                        world_path=world, workers=1, progress=False, figures=False))
    by = {f["mode"]: f for f in doc["flights"]}
    # THEN the conventional DOB flies exactly its no-box flight, the scheduled plan (flown for a
    # box that is not there) pulls the vehicle up (9 mm here: the DOB rejects the feed-forward like
    # any input disturbance), the robust one cancels part of it
    assert by["cdob"]["box_induced_peak_m"] == 0.0
    assert by["idob-scheduled"]["box_induced_peak_m"] > 0.005
    assert by["idob"]["box_induced_peak_m"] < by["idob-scheduled"]["box_induced_peak_m"]
    # AND the paired ratio of a missed grasp compares the height-error peaks
    assert doc["paired"]["idob"]["n_missed"] == 1
    assert doc["paired"]["idob"]["ratio_median"] == pytest.approx(by["idob"]["peak_err_m"] / by["cdob"]["peak_err_m"])
    # AND the replay of that sample flies the same figures and writes the signals
    folder = replay_sample(tmp_path / "m", 0)
    again = {f["mode"]: f for f in json.loads((folder / "flights.json").read_text())["flights"]}
    assert again["idob"]["box_induced_peak_m"] == pytest.approx(by["idob"]["box_induced_peak_m"], abs=1e-12)
    assert (folder / "idob.csv").read_text().startswith("t_s,")


def test_summaries_and_thrust_noise():
    # GIVEN two samples of two modes
    fl = [{"mode": m, "sample": s, "crashed": False, "box_induced_peak_m": p, "thrust_noise_pct": 1.0}
          for m, s, p in (("cdob", 0, 0.04), ("idob", 0, 0.002), ("cdob", 1, 0.05), ("idob", 1, 0.1))]
    summary, paired = summarise(fl)
    # THEN ratios pair sample by sample against the feedback baseline
    assert paired["idob"]["ratio_median"] == pytest.approx((0.05 + 2.0) / 2)
    assert paired["idob"]["worse_fraction"] == 0.5
    assert summary["idob"]["box_induced_peak_m"]["max"] == 0.1
    # AND the thrust noise is the std over the 2 s before the grasp in % of the mean
    import numpy as np

    t = np.arange(0, 5, 0.01)
    th = 0.5 + 0.01 * np.sign(np.sin(2 * np.pi * 10 * t + 0.1))
    assert thrust_noise_pct(t, th, 4.0) == pytest.approx(2.0, rel=0.02)
    assert math.isnan(thrust_noise_pct(t, th, 0.0))


def test_idob_dout_flies_the_robust_plan_synthesised_against_d_out(tmp_path):
    # GIVEN a campaign flying idob (plan from d_out) and idob-lstm (plan from the LSTM's d_p)
    doc = run_campaign(CampaignSettings(out_dir=tmp_path / "d", n=2, seed=5, modes=("cdob", "idob", "idob-lstm"),
                                        workers=1, progress=False, figures=False))
    by = {(f["mode"], f["sample"]): f for f in doc["flights"]}
    # THEN idob-lstm flies a feed-forward through the robust layer (it reports its events)
    for s in (0, 1):
        f = by[("idob-lstm", s)]
        assert f["feedforward"] == by[("idob", s)]["feedforward"]
        assert ("robust" in f) == f["feedforward"]
    # AND it is paired against cdob like idob, and measured against idob sample by sample
    assert doc["paired"]["idob-lstm"]["n"] == 2
    h2h = doc["lstm_contribution"]
    assert (h2h["mode"], h2h["other"], h2h["n"]) == ("idob-lstm", "idob", 2)
    assert "What the LSTM adds" in (tmp_path / "d" / "report.md").read_text()


def test_plan_from_d_out_is_synthesised_against_d_out_not_the_lstms_d_p(shipped_predictor):
    # GIVEN the shipped predictor and one rendered photo of a class-3 box
    import numpy as np

    from companion.control.pipeline import config_for_mode
    from companion.idob import plan_from_frames
    from models.training.boxes import render_box

    predictor = shipped_predictor
    frame = render_box(3, seed=4)
    kw = dict(source="t", predictor=predictor, pipeline_config=config_for_mode("cdob"), carry_s=10.0,
              filter_kind="lookahead", min_confidence=0.0, force_class=3)
    # WHEN plans are built from d_out (the default) and from the LSTM's d_p
    dout = plan_from_frames([frame], **kw)
    lstm = plan_from_frames([frame], disturbance="lstm", **kw)
    d_out, d_p = predictor.disturbance(predictor.class_mass_kg[predictor.classes.index(3)])
    # THEN each plan was designed for its own disturbance, and the summaries say which
    for got, want, name in ((lstm, d_p, "lstm"), (dout, d_out, "dout")):
        designed = np.asarray(got.feedforward.plan.d_p_n)[:len(want)]
        assert np.allclose(designed, want, atol=1e-9), name
        assert got.summary["disturbance"] == name
    # AND an unknown source is refused
    with pytest.raises(ValueError, match="disturbance"):
        plan_from_frames([frame], disturbance="cnn", **kw)


def test_the_campaigns_d_out_plan_is_the_perception_chains_plan_to_the_bit(tmp_path, shipped_predictor):
    # GIVEN a campaign's planner (no plan cache) and the whole perception chain (PyTorch), same weights
    import numpy as np

    from companion.idob import plan_from_frames
    from lab.campaign import _Perception
    from models.training.boxes import render_box

    settings = CampaignSettings(out_dir=tmp_path, n=1, modes=("cdob", "idob"), plan_cache=False)
    planner = _Perception(settings)
    frame = render_box(2, seed=9)
    # WHEN both plan a class-2 box against d_out (the campaign, keyed by the mass in grams, without
    # loading PyTorch)
    mass_g = int(round(shipped_predictor.class_mass_kg[shipped_predictor.classes.index(2)] * 1000))
    got = planner._plan((mass_g, "lookahead", "dout"), frame)
    want = plan_from_frames([frame], source="t", predictor=shipped_predictor,
                            pipeline_config=planner.pipeline, carry_s=planner.carry_s, filter_kind="lookahead",
                            min_confidence=0.0, force_class=2).feedforward
    # THEN the plans are the same numbers, and the campaign's planner never loaded the predictor
    assert planner._predictor is None
    assert got.carry_steps == want.carry_steps
    for name in ("d_p_n", "d_f_n", "e_m"):
        assert np.array_equal(getattr(got.plan, name), getattr(want.plan, name)), name
    assert got.plan.certificate.to_dict() == {**want.plan.certificate.to_dict(),
                                              "synthesis_time_s": got.plan.certificate.synthesis_time_s}


def test_head_to_head_pairs_two_modes_sample_by_sample():
    # GIVEN three samples of idob and idob-dout (sample 2 a missed grasp: peak_err_m is compared)
    from lab.campaign import head_to_head

    fl = [{"mode": m, "sample": s, "box_induced_peak_m": p, "peak_err_m": e, "world": {"missed_grasp": s == 2}}
          for m, s, p, e in (("idob", 0, 0.010, 0.02), ("idob-dout", 0, 0.020, 0.03), ("idob", 1, 0.030, 0.04),
                             ("idob-dout", 1, 0.030, 0.04), ("idob", 2, 0.0, 0.05), ("idob-dout", 2, 0.0, 0.04))]
    # WHEN idob is measured against idob-dout
    h = head_to_head(fl, "idob", "idob-dout")
    # THEN the ratios are per sample (0.5, 1, 1.25), the differences in metres, the counts by > 1 %
    assert h["n"] == 3
    assert h["ratio_median"] == pytest.approx(1.0)
    assert h["diff_median_m"] == pytest.approx(0.0)
    assert h["max_abs_diff_m"] == pytest.approx(0.01)
    assert h["lower_fraction"] == pytest.approx(1 / 3) and h["higher_fraction"] == pytest.approx(1 / 3)
    # AND a mode never flown gives nothing
    assert head_to_head(fl, "idob", "cdob") is None


def _cli(*argv):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "companion.cli", "campaign", *map(str, argv)], capture_output=True,
                          text=True, timeout=600)


def test_config_file_is_the_base_of_every_mode_and_replays_with_the_campaign(tmp_path):
    # GIVEN a [pipeline] table that gates every box out of the robust feed-forward
    cfg = tmp_path / "gated.toml"
    cfg.write_text("[pipeline.robust]\nmin_snr = 100.0\n")
    out = tmp_path / "gated"
    # WHEN a campaign is flown with it
    proc = _cli("--out", out, "--n", "2", "--seed", "11", "--modes", "cdob,idob", "--workers", "1", "--config", cfg,
                "--no-progress", "--no-figures")
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((out / "campaign.json").read_text())
    # THEN it is recorded, and every idob flight followed it (feedback only: the same as cdob)
    assert doc["settings"]["pipeline"]["robust"]["min_snr"] == 100.0
    flights = {(f["mode"], f["sample"]): f for f in doc["flights"]}
    checked = 0
    for i in range(2):
        ff = flights[("idob", i)]
        if ff["world"]["missed_grasp"] or not ff["feedforward"]:
            continue
        checked += 1
        assert any("too small to time" in e[1] for e in ff["robust"]["events"])
        assert ff["box_induced_peak_m"] == pytest.approx(flights[("cdob", i)]["box_induced_peak_m"], abs=1e-9)
    assert checked >= 1
    # AND a sample flown again alone uses the campaign's configuration
    folder = replay_sample(out, 0)
    again = {f["mode"]: f for f in json.loads((folder / "flights.json").read_text())["flights"]}
    assert again["idob"]["box_induced_peak_m"] == pytest.approx(flights[("idob", 0)]["box_induced_peak_m"], rel=1e-12)


@pytest.mark.parametrize("text, match", [("[pipeline.robust]\nmin_snrr = 5.0\n", "min_snrr"),
                                         ("[pipeline.robust]\nmin_snr = -1.0\n", "min_snr"),
                                         ("[mission]\ngrasp_time_s = 5.0\n", "mission")])
def test_bad_config_file_is_refused_with_its_name(tmp_path, text, match):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    proc = _cli("--out", tmp_path / "x", "--n", "1", "--config", cfg, "--no-progress", "--no-figures")
    assert proc.returncode == 2 and match in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "x" / "campaign.json").exists()


@pytest.mark.parametrize("text, match", [("[payload\n", "invalid TOML"), ("[cargo]\nx = 1\n", "unknown table")])
def test_a_bad_world_file_is_refused_before_the_out_folder_is_made(tmp_path, text, match):
    # GIVEN a bad world file WHEN a campaign is started with it
    world = tmp_path / "world.toml"
    world.write_text(text)
    out = tmp_path / "camp"
    proc = _cli("--out", out, "--n", "1", "--world", world, "--workers", "1", "--no-progress", "--no-figures")
    # THEN one line naming the file, exit 2, and no (empty) --out folder left behind
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "world.toml" in lines[0] and match in lines[0], proc.stderr
    assert not out.exists()


def test_a_worker_flies_its_task_without_the_synthesis_stack(tmp_path):
    # GIVEN a sample's task (perception and plans done in this process), pickled as an engine ships it
    import pickle
    import subprocess
    import sys

    from lab.campaign import _Perception, _tasks
    from lab.world import load_world

    settings = CampaignSettings(out_dir=tmp_path, n=2, seed=1, modes=("cdob", "idob", "idob-scheduled"),
                                progress=False, figures=False)
    tasks = [args for _, _, args in _tasks(settings, load_world(None), _Perception(settings), None)]
    assert any(p is not None for args in tasks for p in args[4].values())
    (tmp_path / "tasks.pkl").write_bytes(pickle.dumps(tasks))
    # WHEN a fresh interpreter unpickles and flies them
    code = ("import pickle, sys; from lab.campaign import fly_sample; "
            f"out = [fly_sample(*a) for a in pickle.loads(open({str(tmp_path / 'tasks.pkl')!r}, 'rb').read())]; "
            "print(sum(len(o['flights']) for o in out)); "
            "print(','.join(m for m in ('control', 'scipy.signal', 'torch', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    # THEN every flight is flown and none of python-control, scipy.signal, PyTorch or matplotlib is loaded
    assert out[0] == "6" and out[1] == ""


def test_the_parent_runs_its_blas_on_one_thread_during_a_campaign(tmp_path, monkeypatch):
    # GIVEN a campaign (its body replaced by a probe of the parent's thread pools)
    from threadpoolctl import threadpool_info

    import lab.campaign as campaign

    seen = {}

    def probe(settings):
        seen["blas"] = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
        return {}

    monkeypatch.setattr(campaign, "_run_campaign", probe)
    before = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
    # WHEN it runs THEN every BLAS the parent has loaded (NumPy's at least) runs one thread: the
    # workers have the cores, and a second thread spinning in the parent took them CPU
    campaign.run_campaign(CampaignSettings(out_dir=tmp_path / "c", n=1, progress=False, figures=False))
    assert seen["blas"] and set(seen["blas"]) == {1}
    # and afterwards the process has its own limits back
    assert [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"] == before
