"""The plan cache: reused only for the same context, never trusted blindly, and changes no flight."""

from __future__ import annotations

import logging

import pytest

from lab.campaign import CampaignSettings, run_campaign
from lab.plan_cache import PlanCache, default_cache_dir, plan_fingerprint

FIGURES = ("crashed", "min_z_m", "box_induced_peak_m", "peak_err_m", "thrust_noise_pct")


def _figures(doc):
    return [(f["mode"], f["sample"], *(f[k] for k in FIGURES)) for f in doc["flights"]]


def test_a_second_campaign_reads_its_plans_from_disk_and_flies_the_same(tmp_path):
    # GIVEN an empty cache folder and a campaign that needs image-based plans
    def run(name, **kw):
        return run_campaign(CampaignSettings(out_dir=tmp_path / name, n=2, seed=3, modes=("cdob", "idob"), workers=1,
                                             progress=False, figures=False, plan_cache_dir=tmp_path / "cache", **kw))

    # WHEN it runs twice with the cache, and once without it
    cold, warm, off = run("cold"), run("warm"), run("off", plan_cache=False)
    # THEN the first synthesises and stores its plans, the second synthesises none
    assert cold["timing"]["plans_synthesised"] == cold["timing"]["plans"] >= 1
    assert cold["timing"]["plans_from_disk_cache"] == 0
    # (each plan is stored whole and as the light form a task ships: sequences and robust kernels)
    assert len(list((tmp_path / "cache").glob("plan-*.pkl"))) == 2 * cold["timing"]["plans"]
    assert warm["timing"]["plans_synthesised"] == 0
    assert warm["timing"]["plans_from_disk_cache"] == warm["timing"]["plans"] == cold["timing"]["plans"]
    # AND the reports say where the plans came from
    n = cold["timing"]["plans"]
    assert f"Plans: {n} (0 synthesised, {n} from the plan cache)" in (tmp_path / "warm" / "report.md").read_text()
    assert f"Plans: {n} ({n} synthesised, 0 from the plan cache)" in (tmp_path / "cold" / "report.md").read_text()
    # AND all three fly exactly the same flights
    assert _figures(cold) == _figures(warm) == _figures(off)
    assert off["timing"]["plans_from_disk_cache"] == 0


def test_unreadable_or_foreign_files_are_ignored_with_a_warning(tmp_path, caplog):
    # GIVEN a cache holding one plan
    cache = PlanCache(tmp_path, "context-a")
    cache.put((3, "lookahead", "dout"), {"taps": [1.0, 2.0]})
    assert PlanCache(tmp_path, "context-a").get((3, "lookahead", "dout")) == {"taps": [1.0, 2.0]}
    path = cache._path((3, "lookahead", "dout"))
    # WHEN another context asks for the same key, THEN it misses (another file name)
    assert PlanCache(tmp_path, "context-b").get((3, "lookahead", "dout")) is None
    # WHEN the file is torn, THEN it is ignored with a warning
    path.write_bytes(path.read_bytes()[:20])
    with caplog.at_level(logging.WARNING, logger="lab.plan_cache"):
        assert cache.get((3, "lookahead", "dout")) is None
    assert "unreadable" in caplog.text
    # WHEN a file of another context sits under this name, THEN it is ignored too
    PlanCache(tmp_path, "context-b").put((3, "lookahead", "dout"), {"taps": [9.0]})
    other = PlanCache(tmp_path, "context-b")._path((3, "lookahead", "dout"))
    other.replace(path)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="lab.plan_cache"):
        assert cache.get((3, "lookahead", "dout")) is None
    assert "another context" in caplog.text


def test_an_unwritable_cache_is_logged_and_the_campaign_goes_on(tmp_path, caplog):
    # GIVEN a cache "folder" that is a file
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    cache = PlanCache(blocker, "context")
    # WHEN a plan is stored, THEN nothing is raised, a warning says why, and nothing is read back
    with caplog.at_level(logging.WARNING, logger="lab.plan_cache"):
        cache.put((1, "causal", "dout"), [1.0])
    assert "cannot write" in caplog.text
    assert cache.get((1, "causal", "dout")) is None and cache.writes == 0


@pytest.mark.parametrize("change", ["carry", "config", "weights"])
def test_the_fingerprint_follows_what_a_plan_depends_on(tmp_path, change):
    # GIVEN the fingerprint of the shipped checkpoints, the default configuration and a 10 s carry
    import shutil

    from companion.control.pipeline import config_for_mode
    from models.checkpoint import WEIGHTS_DIR

    cfg = config_for_mode("cdob")
    base = plan_fingerprint(None, cfg, 10.0)
    assert plan_fingerprint(None, config_for_mode("cdob"), 10.0) == base  # deterministic
    # WHEN one of its inputs changes, THEN so does the fingerprint
    if change == "carry":
        other = plan_fingerprint(None, cfg, 9.0)
    elif change == "config":
        other = plan_fingerprint(None, config_for_mode("cdob-paper"), 10.0)
    else:
        copy = tmp_path / "weights"
        shutil.copytree(WEIGHTS_DIR, copy)
        assert plan_fingerprint(copy, cfg, 10.0) == base  # the same content elsewhere
        (copy / "notes.txt").write_text("not a checkpoint")
        assert plan_fingerprint(copy, cfg, 10.0) == base  # files the predictor does not read
        card = next(p for p in sorted(copy.iterdir()) if p.suffix == ".json")
        card.write_text(card.read_text() + " ")
        other = plan_fingerprint(copy, cfg, 10.0)
    assert other != base


def test_the_default_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("COMPANION_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c" / "plans"
    monkeypatch.delenv("COMPANION_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x" / "companion" / "plans"


def test_a_campaign_on_cached_plans_never_imports_the_synthesis_stack_or_torch(tmp_path):
    # GIVEN a plan cache filled by a first campaign
    import subprocess
    import sys

    code = ("import sys; from pathlib import Path; from lab.campaign import CampaignSettings, run_campaign; "
            f"doc = run_campaign(CampaignSettings(out_dir=Path({str(tmp_path)!r}) / sys.argv[1], n=3, seed=5, "
            "modes=('cdob', 'idob'), workers=1, progress=False, figures=False, "
            f"plan_cache_dir=Path({str(tmp_path)!r}) / 'cache')); "
            "print(doc['timing']['plans_synthesised'], doc['timing']['plans_from_disk_cache'], doc['timing']['plans'], "
            "'companion.control.synthesis' in sys.modules, 'torch' in sys.modules, 'control' in sys.modules)")

    def run(name):
        out = subprocess.run([sys.executable, "-c", code, name], capture_output=True, text=True, check=True)
        return out.stdout.split()

    cold, warm = run("cold"), run("warm")
    # THEN the first synthesises its plans against d_out without PyTorch (the class's mass and the
    # prior are all a d_out plan needs) and without python-control (the plan's systems are the
    # package's own, companion.control.lti)
    assert cold[0] == cold[2] and cold[3] == "True" and cold[4] == "False" and cold[5] == "False"
    # WHEN the second campaign runs THEN its plans all come from the cache and neither the synthesis
    # nor PyTorch (the photos are classified without it) is ever loaded
    assert warm[0] == "0" and warm[1] == warm[2] == cold[2] and warm[3] == "False" and warm[4] == "False"
