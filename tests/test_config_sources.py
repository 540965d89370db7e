"""Where each config value comes from: every key is marked the paper's or ours, the `paper` preset sets exactly
the keys marked `(paper: X)` to X, docs/EQUATIONS.md lists the same, and every function it names exists."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import io
import re
import tokenize
import typing
from pathlib import Path

import pytest

import dlrecon.config as config_module
from dlrecon.config import PRESETS, Config, apply_overrides, parse_value, preset_overrides, section_names

ROOT = Path(__file__).resolve().parents[1]
CONFIG_PY = Path(config_module.__file__)
EQUATIONS_MD = ROOT / "docs" / "EQUATIONS.md"
SECTION_CLASSES = {f.name: type(getattr(Config(), f.name)).__name__ for f in dataclasses.fields(Config)}


def _field_comments() -> dict[str, tuple[str, str]]:
    """{'section.key': (origin, comment)} from dlrecon/config.py's source, origin 'paper' or 'ours' (or '' when
    the key says neither): a key's own trailing comment, else a `# --- ours` line above it in its class, else a
    class docstring starting "Not in the paper"."""
    text = CONFIG_PY.read_text()
    comments = {}  # line number -> (comment text, whether the line holds only the comment)
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = (tok.string.lstrip("#").strip(), tok.line.strip().startswith("#"))
    by_class = {cls: sec for sec, cls in SECTION_CLASSES.items()}
    out = {}
    for node in ast.parse(text).body:
        if not (isinstance(node, ast.ClassDef) and node.name in by_class):
            continue
        whole = (ast.get_docstring(node) or "").startswith("Not in the paper")
        for item in node.body:
            if not (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)):
                continue
            own, alone = comments.get(item.end_lineno, ("", True))
            own = "" if alone else own  # only a comment after the field on its own line is the field's
            block = [c for ln, (c, alone) in comments.items() if alone and node.lineno < ln < item.lineno
                     and c.startswith("---")]
            origin = ("paper" if own.startswith("paper") else "ours" if own.startswith("ours")
                      else "ours" if whole or (block and block[-1].startswith("--- ours")) else "")
            out[f"{by_class[node.name]}.{item.target.id}"] = (origin, own)
    return out


def _typed(config: Config, key: str, raw: str):
    section, name = key.split(".")
    return parse_value(raw, typing.get_type_hints(type(config.section(section)))[name])


def _preset_dict(name: str) -> dict[str, str]:
    return dict(item.split("=", 1) for item in preset_overrides(name))


def test_every_config_key_says_whether_it_is_the_papers_or_ours():
    marks = _field_comments()
    every = {f"{s}.{f.name}" for s in section_names() for f in dataclasses.fields(Config().section(s))}
    assert set(marks) == every  # the parser saw every key of every section
    unmarked = sorted(k for k, (origin, _) in marks.items() if not origin)
    assert not unmarked, f"config keys with no 'paper ...' or 'ours ...' comment: {unmarked}"
    paper = {k for k, (origin, _) in marks.items() if origin == "paper"}
    # the paper's constants stated in §4.1 and its switches are among them, and nothing from ingest or export
    assert {"precompute.tau_sim", "map.lambda_c", "map.lambda_reg", "map.lambda_ssim", "map.tau_var", "map.delta",
            "map.tau_prune", "map.gamma", "refine.tau_match", "refine.tau_grad", "track.use_probability"} <= paper
    assert not {k for k in paper if k.split(".")[0] in ("ingest", "export")}
    assert marks["track.weight_power"][0] == marks["track.prob_dilation"][0] == "ours"


def test_the_paper_preset_sets_exactly_the_keys_marked_paper_x_to_x():
    marked = {}
    for key, (_, comment) in _field_comments().items():
        m = re.search(r"\(paper: ([^;),]+)", comment)
        if m:
            marked[key] = m.group(1).strip()
    preset = _preset_dict("paper")
    assert set(marked) == set(preset)
    base, c = Config(), apply_overrides(Config(), preset_overrides("paper"))
    for key, raw in preset.items():
        assert _typed(base, key, marked[key]) == _typed(base, key, raw), key
    changed = {f"{s}.{k}" for s in section_names() for k, v in c.to_dict()[s].items() if v != base.to_dict()[s][k]}
    assert changed == set(preset)  # every listed key changes, and no other
    # the ones the issue names, and the paper's own values for them
    assert (c.track.weight_power, c.track.prob_dilation, c.track.vote_confidence) == (1.0, 0.0, 0.0)
    assert c.track.reprojection_cue is False and c.track.sigma == 1.0
    # the paper's constants are already the defaults: the preset leaves them alone
    assert (c.map.tau_prune, c.map.delta, c.map.gamma, c.precompute.tau_sim) == (0.8, 0.3, 0.5, 0.7)


def test_the_paper_preset_table_in_equations_md_lists_the_preset():
    rows = re.findall(r"^\| `(\w+\.\w+)` \| `([^`]*)` \| `([^`]*)` \|", EQUATIONS_MD.read_text(), re.M)
    assert rows, "docs/EQUATIONS.md has no preset table"
    base = Config()
    table = {key: (ours, paper) for key, ours, paper in rows}
    preset = _preset_dict("paper")
    assert set(table) == set(preset)
    for key, (ours, paper) in table.items():
        section, name = key.split(".")
        assert _typed(base, key, ours) == getattr(base.section(section), name), f"{key}: the table's default"
        assert _typed(base, key, paper) == _typed(base, key, preset[key]), f"{key}: the table's paper value"


def _named_functions() -> list[tuple[str, str]]:
    return re.findall(r"`(dlrecon(?:\.\w+)+):([\w.]+)`", EQUATIONS_MD.read_text())


def test_equations_md_covers_every_numbered_equation():
    numbered = re.findall(r"^\| (\d+) \|", EQUATIONS_MD.read_text(), re.M)
    tex = (ROOT.parent / "shared" / "reference" / "dl-slam.tex")
    expected = list(range(1, 15))
    if tex.exists():  # the paper's source is beside the checkouts here, not in the repository
        body = tex.read_text()
        expected = list(range(1, len(re.findall(r"^\s*\\begin\{equation\}", body, re.M)) + 1))
    assert [int(n) for n in numbered] == expected
    assert len(_named_functions()) >= 30


@pytest.mark.parametrize("module, name", sorted(set(_named_functions())))
def test_every_function_equations_md_names_exists(module, name):
    obj = importlib.import_module(module)
    for part in name.split("."):
        assert hasattr(obj, part), f"docs/EQUATIONS.md names {module}:{name}, which does not exist"
        obj = getattr(obj, part)
    assert callable(obj)


def test_every_preset_names_real_keys_with_valid_values():
    for name in PRESETS:
        overrides = preset_overrides(name)
        cfg = apply_overrides(Config(), overrides)  # raises DlreconError on a bad key or value
        for item in overrides:  # ... and each one took: the config now holds the value it names
            key, value = item.split("=", 1)
            section, field = key.split(".")
            got = getattr(getattr(cfg, section), field)
            want = value.lower() == "true" if isinstance(got, bool) else type(got)(value)
            assert got == want, (name, item, got)
