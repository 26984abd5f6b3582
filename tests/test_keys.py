"""Content keys name cache files and sweep jobs: a resumed sweep and a warm cache find their
files only if the keys stay the same.  These tests pin known key values; if you change what
a key covers on purpose (and bump the version constant beside it), update the value here."""

from types import SimpleNamespace

import pytest

import caosweep.engine.calibration as calibration
import caosweep.engine.screens as screens
import caosweep.sweep.expand as expand
from caosweep.config import SystemConfig
from caosweep.engine.loop import turbulence_group

_INPUTS = {"version": 1, "D": 8.0, "stage1": {"n_subap": 40}}


@pytest.fixture
def pinned(monkeypatch):
    """Keys independent of the package's version constants (package version, screen model
    SCREENS_VERSION, both part of the job keys since the screen model changed) and of
    calibration inputs."""
    monkeypatch.setattr(expand, "__version__", "0.0.0")
    monkeypatch.setattr(screens, "SCREENS_VERSION", 1)
    monkeypatch.setattr(calibration, "calibration_inputs", lambda cfg: dict(_INPUTS))


def test_job_and_budget_keys_unchanged(pinned):
    cfg = SimpleNamespace(to_json=lambda: '{"a": 1}')
    assert expand.job_key(cfg) == "c0cd74df70b03ef924d5"
    assert expand.budget_key(cfg) == "38e54c0107fe75fa7a59"


def test_calibration_keys_unchanged(pinned):
    cfg = SimpleNamespace(fast=SimpleNamespace(pyramid_binning=2))
    assert calibration.calibration_key(cfg) == "9c53f5a7a02decc9"
    assert calibration.coarse_stage2_key(cfg) == "db33d85bee84e2ac"


def test_turbulence_and_screen_keys_unchanged(pinned):
    cfg = SystemConfig()
    assert turbulence_group(cfg) == "0e45061a008d1216"
    assert screens.screens_key(cfg.atmosphere, 72, 0.1, (5, (0,))) == "1d149812e95abf7a8a5a"
