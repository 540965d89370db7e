"""Named presets (`--preset`): the paper's ablation rows, applied before --set and saved with the run."""

from __future__ import annotations

import pytest
import yaml

from conftest import run_cli, write_tum_folder
from dlrecon.config import PRESETS, Config, apply_overrides, preset_overrides
from dlrecon.errors import DlreconError


def test_every_preset_applies_cleanly_and_changes_what_it_names():
    for name, items in PRESETS.items():
        c = apply_overrides(Config(), preset_overrides(name))
        for item in items:
            key, _ = item.split("=", 1)
            section, field = key.split(".")
            assert getattr(getattr(c, section), field) != getattr(getattr(Config(), section), field), (name, key)


def test_no_pixel_switches_off_both_uses_of_pixel_probability():
    c = apply_overrides(Config(), preset_overrides("paper-no-pixel"))
    assert c.track.use_probability is False and c.map.use_pixel_probability is False
    assert c.map.use_pruning is True and c.refine.enabled is True


def test_unknown_preset_is_an_error_naming_the_choices():
    with pytest.raises(DlreconError, match="unknown preset 'paper-none'.*paper-no-object"):
        preset_overrides("paper-none")


def test_preset_through_the_cli_is_saved_and_set_still_wins(tmp_path):
    scene = write_tum_folder(tmp_path / "scene", n=4, with_depth=False)
    run = tmp_path / "run"
    proc = run_cli("process", scene, "-o", run, "--until", "ingest", "--preset", "paper-no-object",
                   "--set", "refine.enabled=false")
    assert proc.returncode == 0, proc.stderr
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["map"]["use_pruning"] is False and saved["refine"]["enabled"] is False
    bad = run_cli("process", scene, "-o", tmp_path / "run2", "--preset", "nope")
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "unknown preset 'nope'" in bad.stderr
