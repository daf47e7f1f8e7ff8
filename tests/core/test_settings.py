"""Settings precedence: flags, then the environment, then a command's own defaults, then the package's."""

from __future__ import annotations

import argparse

from jlaw_gtsam.commands.common import add_settings_arguments, settings_from
from jlaw_gtsam.core.parallel import available_cores
from jlaw_gtsam.core.settings import Settings


def test_a_command_default_sits_between_the_environment_and_the_package_default():
    cores = available_cores()
    assert Settings.resolve(environ={}).workers == 1
    assert Settings.resolve(environ={}, defaults={"workers": 0}).workers == cores
    assert Settings.resolve(environ={"JLAW_WORKERS": "1"}, defaults={"workers": 0}).workers == 1
    assert Settings.resolve(environ={"JLAW_WORKERS": "1"}, defaults={"workers": 0}, workers=3).workers == 3


def test_demo_and_experiment_use_every_core_unless_told(monkeypatch):
    monkeypatch.delenv("JLAW_WORKERS", raising=False)
    p = argparse.ArgumentParser()
    add_settings_arguments(p, workers_default="one per core")
    assert settings_from(p.parse_args([]), workers=0).workers == available_cores()
    assert settings_from(p.parse_args(["--workers", "1"]), workers=0).workers == 1
    monkeypatch.setenv("JLAW_WORKERS", "1")
    assert settings_from(p.parse_args([]), workers=0).workers == 1
    assert "one per core" in p.format_help()
