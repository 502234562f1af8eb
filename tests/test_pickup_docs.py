"""docs/pickup.md names every key of the pickup world, the campaign worlds and the mission."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from companion.pickup import OUTCOMES, PickupConfig
from lab.pickup import PICKUP_SCHEMA
from sitl_stub.pickup import LoadCellParams, PickupParams

DOC = (Path(__file__).resolve().parents[1] / "docs" / "pickup.md").read_text()


@pytest.mark.parametrize("cls", [PickupParams, LoadCellParams, PickupConfig])
def test_every_setting_is_documented(cls):
    # GIVEN a settings class of the pickup scenario THEN each of its keys appears in the page, as code
    missing = [f.name for f in dataclasses.fields(cls) if f"`{f.name}`" not in DOC]
    assert not missing, f"{cls.__name__}: {missing} not in docs/pickup.md"


def test_every_world_key_and_outcome_is_documented():
    # GIVEN the campaign worlds' schema and the outcomes THEN the page names each (table.key, outcome)
    missing = [f"{t}.{k}" for t, keys in PICKUP_SCHEMA.items() for k in keys if f"`{t}.{k}`" not in DOC]
    missing += [o for o in OUTCOMES if f"`{o}`" not in DOC]
    assert not missing, f"{missing} not in docs/pickup.md"
