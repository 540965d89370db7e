import re

import pytest

from dlrecon.config import Config, apply_overrides, load_yaml
from dlrecon.errors import DlreconError


def test_defaults_are_the_papers_values():
    c = Config()
    assert c.precompute.tau_sim == 0.7
    assert (c.map.lambda_c, c.map.lambda_reg, c.map.lambda_ssim, c.map.tau_var) == (0.5, 10.0, 0.2, 0.002)
    assert (c.map.delta, c.map.tau_prune, c.map.gamma, c.map.confirm_keyframes) == (0.3, 0.8, 0.5, 3)
    assert (c.refine.tau_match, c.refine.tau_grad, c.refine.merge_keyframes) == (0.8, 3, 3)


def test_overrides_are_typed():
    c = apply_overrides(Config(), ["map.gamma=0.25", "track.use_probability=false", "ingest.end=40",
                                   "ingest.intrinsics=[500, 500, 320, 240]", "export.formats=ply,tum", "ingest.end=null"])
    assert c.map.gamma == 0.25 and c.track.use_probability is False and c.ingest.end is None
    assert c.ingest.intrinsics == [500.0, 500.0, 320.0, 240.0]
    assert c.export.formats == ["ply", "tum"]


@pytest.mark.parametrize("item, message", [
    ("map.gama=1", "unknown config key 'map.gama'"),
    ("mapp.gamma=1", "unknown config section 'mapp'"),
    ("gamma=1", "must be section.key"),
    ("map.gamma", "expects section.key=value"),
    ("map.gamma=abc", "expected a number"),
    ("map.tau_prune=1.5", "above the maximum"),
    ("ingest.stride=0", "below the minimum"),
    ("ingest.stride=1.5", "expected an integer"),
    ("track.use_probability=2", "expected true or false"),
    ("precompute.segmenter=magic", "not one of"),
])
def test_bad_overrides_name_the_problem(item, message):
    with pytest.raises(DlreconError, match=message):
        apply_overrides(Config(), [item])


def test_yaml_round_trip_and_hash(tmp_path):
    c = apply_overrides(Config(), ["map.gamma=0.4", "ingest.long_side=320"])
    c.save(tmp_path / "c.yaml")
    back = load_yaml(tmp_path / "c.yaml")
    assert back.to_dict() == c.to_dict()
    assert back.section_hash("map") == c.section_hash("map")
    assert back.section_hash("map") != Config().section_hash("map")
    assert back.section_hash("track") == Config().section_hash("track")


def test_yaml_errors(tmp_path):
    (tmp_path / "bad.yaml").write_text("map: {gamma: [1, 2}")
    with pytest.raises(DlreconError, match="not valid YAML"):
        load_yaml(tmp_path / "bad.yaml")
    (tmp_path / "unknown.yaml").write_text("map:\n  colour: 1\n")
    with pytest.raises(DlreconError, match="unknown config key 'map.colour'"):
        load_yaml(tmp_path / "unknown.yaml")
    with pytest.raises(DlreconError, match="not found"):
        load_yaml(tmp_path / "missing.yaml")


@pytest.mark.parametrize("item, message", [
    ("ingest.fov_deg=nan", "expected a finite number"),
    ("ingest.fov_deg=inf", "expected a finite number"),
    ("ingest.fov_deg=.nan", "expected a number"),
    ("map.densify_grad=-inf", "expected a finite number"),
    ("ingest.intrinsics=500,nan,320,240", "ingest.intrinsics[1]: expected a finite number"),
    ("ingest.stride=inf", "expected an integer"),
    ("track.use_depth=yes", "expected true or false"),
    ("track.use_depth=on", "expected true or false"),
])
def test_non_finite_numbers_and_yaml11_booleans_are_refused(item, message):
    with pytest.raises(DlreconError, match=re.escape(message)):
        apply_overrides(Config(), [item])


def test_values_are_parsed_by_the_type_of_their_field(tmp_path):
    c = apply_overrides(Config(), ["precompute.motion=off", "map.densify_grad=2e-4", "track.use_depth=False",
                                   "ingest.max_frames=1e2", "precompute.segmenter_model=null", "ingest.fps=30"])
    assert c.precompute.motion == "off" and c.map.densify_grad == 2e-4 and c.track.use_depth is False
    assert c.ingest.max_frames == 100 and c.precompute.segmenter_model is None and c.ingest.fps == 30.0
    (tmp_path / "c.yaml").write_text("precompute: {motion: off}\nmap: {densify_grad: 2e-4}\n")
    back = load_yaml(tmp_path / "c.yaml")
    assert back.precompute.motion == "off" and back.map.densify_grad == 2e-4
    (tmp_path / "nan.yaml").write_text("ingest: {fov_deg: .nan}\n")
    with pytest.raises(DlreconError, match="expected a finite number"):
        load_yaml(tmp_path / "nan.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")
    with pytest.raises(DlreconError, match="not a text"):
        load_yaml(tmp_path / "bin.yaml")
