"""Deployment settings from ZENRL_* variables: every field gets its declared type."""

from __future__ import annotations

import dataclasses

import pytest

from services.common.jobs import new_instance_id
from services.common.settings import Settings, load_settings
from shared.bus import keys


def test_numbers_and_flags_from_the_environment_get_their_types():
    settings = load_settings({"ZENRL_TORCH_THREADS": "1", "ZENRL_LEASE_MS": "2000",
                              "ZENRL_API_PORT": "9000", "ZENRL_SHM": "false",
                              "ZENRL_CONNECT": "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447"})  # fmt: skip
    assert settings.torch_threads == 1 and settings.lease_ms == 2000 and settings.api_port == 9000
    assert settings.shm is False
    assert list(settings.connect) == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]


def test_every_int_field_is_parsed_as_an_int():
    """A new int field must not stay a string (ZENRL_TORCH_THREADS once crashed the learner)."""
    ints = [f.name for f in dataclasses.fields(Settings) if f.type in (int, "int")]
    settings = load_settings({f"ZENRL_{name.upper()}": "3" for name in ints})
    assert ints and all(getattr(settings, name) == 3 for name in ints)


def test_bad_values_are_refused_with_the_variable_named():
    with pytest.raises(ValueError, match="ZENRL_TORCH_THREADS"):
        load_settings({"ZENRL_TORCH_THREADS": "many"})


def test_instance_ids_name_their_machine_and_stay_key_segments():
    labelled = new_instance_id("actor", "gpu 3.lab")
    assert labelled.startswith("actor-gpu-3.lab-") and keys.check_id(labelled)
    assert new_instance_id("actor", "gpu 3.lab") != labelled  # the random suffix
    assert keys.check_id(new_instance_id("evaluator", "h" * 200))  # cut to fit 64 characters
    assert new_instance_id("learner", "//").startswith("learner-")
    assert keys.check_id(new_instance_id("actor"))  # this machine's host name, whatever it is
    assert load_settings({"ZENRL_HOST_LABEL": "a1"}).host_label == "a1"
