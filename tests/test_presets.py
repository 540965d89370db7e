"""Named presets (`--preset`): the paper's ablation rows, applied before --set and saved with the run."""

from __future__ import annotations

import pytest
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


def test_preset_through_the_cli_reaches_the_config_and_set_still_wins(tmp_path):
    from pipelines.cli import _prepare, build_parser
    from pipelines.runner import RunFolder
    from pipelines.stages import STAGES

    args = build_parser().parse_args(["process", str(tmp_path), "-o", str(tmp_path / "run"), "--preset", "paper-no-object",
                                      "--set", "refine.enabled=false", "--set", "map.use_pruning=true"])
    config = _prepare(RunFolder(args.output, STAGES), args, [])
    assert config.refine.enabled is False and config.map.use_pruning is True  # --set after the preset
    args = build_parser().parse_args(["process", str(tmp_path), "-o", str(tmp_path / "run"), "--preset", "paper-no-pixel"])
    config = _prepare(RunFolder(args.output, STAGES), args, [])
    assert config.track.use_probability is False and config.map.use_pixel_probability is False


def test_unknown_preset_through_the_cli_is_one_line(tmp_path):
    scene = write_tum_folder(tmp_path / "scene", n=4, with_depth=False)
    bad = run_cli("process", scene, "-o", tmp_path / "run2", "--preset", "nope")
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "unknown preset 'nope'" in bad.stderr
    assert not (tmp_path / "run2").exists()

