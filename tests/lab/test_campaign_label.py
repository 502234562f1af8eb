"""Plans for the mass flown: the label's declared mass in the flight's plan and the campaign's."""

from __future__ import annotations

import numpy as np
import pytest

from models.training.box_label import BoxLabel


@pytest.fixture(scope="module")
def predictor():
    from companion.idob import load_predictor

    return load_predictor(None, 10.0)


def test_plan_is_synthesised_for_the_declared_mass_and_scales_with_it(predictor) -> None:
    # GIVEN a class-5 box labelled 0.463 kg, photographed without nuisance (the CNN names its class)
    from companion.control.pipeline import config_for_mode
    from companion.idob import plan_from_frames
    from models.training.boxes import render_box

    frame = render_box(5, seed=96_010, nuisance="none", label=BoxLabel(42, 0.463))
    kw = dict(source="t", predictor=predictor, pipeline_config=config_for_mode("cdob"), carry_s=10.0,
              filter_kind="lookahead", min_confidence=0.0)
    # WHEN planned from the photo, and for the class's 0.5 kg
    labelled = plan_from_frames([frame], **kw)
    by_class = plan_from_frames([frame], force_class=5, **kw)
    # THEN the photo's plan flies the label's mass, designed on that mass's disturbance
    s = labelled.summary
    assert (s["weight_source"], s["label_text"], s["flown_mass_kg"]) == ("label", "P0000042/W0463", 0.463)
    d_out, _ = predictor.disturbance(0.463)
    assert np.allclose(np.asarray(labelled.feedforward.plan.d_p_n)[:len(d_out)], d_out, atol=1e-9)
    # AND both plans are certified, the feed-forward in proportion to the mass (a linear loop)
    assert s["certificate"]["passed"] and by_class.summary["certificate"]["passed"]
    a = np.asarray(labelled.feedforward.plan.sequence().d_f_n)
    b = np.asarray(by_class.feedforward.plan.sequence().d_f_n)
    assert np.max(np.abs(a - b * 0.463 / 0.5)) <= 1e-6 * np.max(np.abs(a))


def test_campaign_plans_per_mass_flown(tmp_path) -> None:
    # GIVEN a campaign whose boxes all carry a true label
    from lab.campaign import CampaignSettings, _Perception, parcel_label
    from lab.world import load_world, sample_world

    settings = CampaignSettings(out_dir=tmp_path, n=2, seed=5, modes=("cdob", "idob"), label_fraction=1.0,
                                plan_cache=False, progress=False, figures=False)
    perception = _Perception(settings)
    dist = load_world("matched")
    # WHEN a sample is perceived
    for sample in range(6):
        world = sample_world(dist, settings.seed, sample, t_grasp_s=3.5, t_release_s=13.5)
        label, wrong = parcel_label(settings, sample, world)
        rec, plans = perception.perceive(settings.seed, sample, world)
        # THEN the record says what was read and flown, and the label declares the true mass
        assert label is not None and not wrong and rec["label"]
        assert label.declared_mass_kg == pytest.approx(world.box_mass_kg, abs=5e-4)
        if rec["label_read"]:
            assert rec["weight_source"] == "label" and rec["planned_mass_kg"] == label.declared_mass_kg
            break
    else:
        pytest.fail("no label read in six matched-world photos")
    # AND the plan is keyed by the mass flown, in grams
    assert plans["idob"] is not None
    assert (round(label.declared_mass_kg * 1000), "lookahead", "dout") in perception.plans_seen


def test_campaign_label_settings_are_checked(tmp_path) -> None:
    from lab.campaign import CampaignSettings

    with pytest.raises(ValueError, match="--label-fraction must be in"):
        CampaignSettings(out_dir=tmp_path, label_fraction=1.2)
