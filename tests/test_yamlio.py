"""sewtwin.yamlio: one safe parse, caps, YAML 1.2 numbers, duplicate keys, line map."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from sewtwin.errors import ConfigError
from sewtwin.yamlio import field_line, load_yaml, parse_yaml

ROOT = Path(__file__).resolve().parents[1]
HAT = ROOT / "twin" / "examples" / "hat.yaml"
FUZZ_N = int(os.environ.get("SEWTWIN_FUZZ_EXAMPLES", "0")) or 40


def _err(text, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as ei:
        parse_yaml(text, file="c.yaml", **kw)
    msg = ei.value.one_line()
    assert "\n" not in msg and msg.startswith("c.yaml")
    assert "<unicode string>" not in msg
    return ei.value


def _pyyaml_line_map(node, path="", out=None):
    """Oracle: field path -> line from PyYAML's own composer marks."""
    out = {} if out is None else out
    out.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            sub = f"{path}.{k.value}" if path else str(k.value)
            out[sub] = v.start_mark.line + 1
            out.setdefault(sub + ":key", k.start_mark.line + 1)
            _pyyaml_line_map(v, sub, out)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            out[f"{path}[{i}]"] = v.start_mark.line + 1
            _pyyaml_line_map(v, f"{path}[{i}]", out)
    return out


def test_hat_cell_matches_pyyaml_data_and_marks():
    text = HAT.read_text()
    doc = load_yaml(HAT, what="cell")
    assert doc.data == yaml.safe_load(text)
    assert doc.lines == _pyyaml_line_map(yaml.compose(text, Loader=yaml.SafeLoader))
    assert doc.file == HAT


def test_yaml12_floats_and_core_schema():
    d = parse_yaml("a: 1e-4\nb: [1.0e+3, .5, -.5e3, .inf, -.Inf, 0x1F, 0o17, 0755, +1, -0]\n"
                   "c: [yes, no, on, 'true', true, FALSE, ~, null, '', 12:30, 1_000]\n"
                   "d: [!!float 3, !!str 4, !!int '5', !!null '', \"1e-4\"]\n").data
    assert d["a"] == 1e-4 and isinstance(d["a"], float)
    assert d["b"][:5] == [1000.0, 0.5, -500.0, math.inf, -math.inf]
    assert d["b"][5:] == [31, 15, 755, 1, 0]
    assert d["c"] == ["yes", "no", "on", "true", True, False, None, None, "", "12:30", "1_000"]
    assert d["d"] == [3.0, "4", 5, None, "1e-4"] and isinstance(d["d"][0], float)
    assert math.isnan(parse_yaml("x: .nan").data["x"])


def test_duplicate_key_names_both_lines():
    e = _err("name: a\nprocess:\n  T: 1\n  T: 2\n")
    assert e.line == 4 and e.field == "process.T" and "first at line 3" in e.message


@pytest.mark.parametrize("digits", [400, 5000])
def test_huge_integer_refused(digits):
    e = _err("x: 1\nsampling_time_s: 1" + "0" * digits + "\n")
    assert e.line == 2 and e.field == "sampling_time_s" and "integer too large" in e.message
    # leading zeros are not digits of the value
    assert parse_yaml("x: " + "0" * 5000 + "7").data == {"x": 7}
    assert parse_yaml(f"x: {2 ** 63}").data == {"x": 2 ** 63}


def test_recursive_alias_refused():
    e = _err("a: 1\nloop: &a [*a]\n")
    assert e.line == 2 and "recursive alias" in e.message


def test_alias_bomb_refused_fast():
    text = 'l0: &l0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    for i in range(1, 10):
        text += f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]\n"
    t0 = time.process_time()
    e = _err(text)
    assert "more than 1000000 YAML nodes" in e.message
    assert time.process_time() - t0 < 5.0  # the expansion is counted, never performed


def test_aliases_and_merge_keys_expand():
    d = parse_yaml("base: &b {x: 1, y: 2}\nl: &l [1, 2]\nd:\n  <<: *b\n  y: 5\n  z: *l\n")
    assert d.data["d"] == {"x": 1, "y": 5, "z": [1, 2]}
    assert d.lines["d.z[1]"] == 2 and d.lines["d.y"] == 5
    with pytest.raises(ConfigError, match="merge key"):
        parse_yaml("a:\n  <<: 3\n")
    assert parse_yaml("a: &a [1]\nb: *a\n", max_nodes=7).data == {"a": [1], "b": [1]}
    with pytest.raises(ConfigError, match="more than 6 YAML nodes"):
        parse_yaml("a: &a [1]\nb: *a\n", max_nodes=6)


@pytest.mark.parametrize("text", ["[" * 5000 + "]" * 5000, "- " * 5000 + "x",
                                  "".join("  " * i + "a:\n" for i in range(3000))])
def test_deep_nesting_refused(text):
    e = _err(text)
    assert "nesting deeper than 50 levels" in e.message and e.line is not None


def test_deep_nesting_through_alias_refused():
    inner = "[" * 30 + "]" * 30
    e = _err(f"a: &a {inner}\nb: " + "[" * 25 + "*a" + "]" * 25 + "\n")
    assert e.line == 2 and "alias *a expands" in e.message


def test_deep_nesting_pure_python_parser(monkeypatch):
    monkeypatch.setattr(yaml, "__with_libyaml__", False)
    assert "nesting deeper" in _err("[" * 5000 + "]" * 5000).message
    assert parse_yaml("a: [1e-4]").data == {"a": [1e-4]}


@pytest.mark.parametrize("text, line, fragment", [
    ("a: [1, 2\nb: 3\n", 2, "YAML syntax error"),
    ("a: 1\nb:\tb\n\x00\n", 3, "unacceptable character #x0000"),
    ("a: 1\n  b: 2\n", 2, "YAML syntax error"),
    ("---\na: 1\n---\nb: 2\n", 3, "one YAML document"),
    ("a: *nope\n", 1, "undefined alias"),
    ("a: !!python/object:os.system x\n", 1, "unsupported YAML tag"),
    ("a: !!binary aGk=\n", 1, "unsupported YAML tag"),
    ("? [1]\n: 2\n", 1, "mapping key must be a plain value"),
    ("a: !!int 1.5\n", 1, "tag !!int"),
])
def test_errors_are_one_line_with_file_and_line(text, line, fragment):
    e = _err(text)
    assert e.line == line and fragment in e.message


def test_size_cap_checked_before_reading(tmp_path):
    big = tmp_path / "big.yaml"
    with open(big, "wb") as f:  # sparse: 50 MB on paper, nothing on disk
        f.truncate(50 * 1024 * 1024)
    t0 = time.process_time()
    with pytest.raises(ConfigError, match=r"cell file too large: 52428800 bytes \(at most "
                                          r"4194304 bytes"):
        load_yaml(big, what="cell")
    assert time.process_time() - t0 < 1.0
    small = tmp_path / "s.yaml"
    small.write_text("a: [1, 2, 3]\n")
    with pytest.raises(ConfigError, match="too large"):
        load_yaml(small, max_bytes=10)


def test_device_without_size_is_capped():
    with pytest.raises(ConfigError, match="too large: more than 1000 bytes"):
        load_yaml("/dev/zero", max_bytes=1000)


def test_unreadable_files(tmp_path):
    for p, frag in ((tmp_path / "missing.yaml", "cannot read views file: no such file"),
                    (tmp_path, "cannot read views file: it is a folder")):
        with pytest.raises(ConfigError, match=frag):
            load_yaml(p, what="views")
    assert load_yaml("/dev/null").data is None
    bad = tmp_path / "b.yaml"
    bad.write_bytes(b"a: 1\nb: \xff\n")
    e = pytest.raises(ConfigError, load_yaml, bad).value
    assert e.line == 2 and "not a text file" in e.message
    bom = tmp_path / "bom.yaml"
    bom.write_bytes(b"\xef\xbb\xbfa: 1\n")
    assert load_yaml(bom).data == {"a": 1}


def test_field_line_falls_back_to_parent():
    doc = parse_yaml("a:\n  b: [1, 2]\nc: 3\n", file="f.yaml")
    assert doc.line("a.b[1]") == 2 and doc.line("a.b[7]") == 2 and doc.line("a.zz") == 2
    assert doc.line("nope.x") == 1 and field_line({}, "x") is None
    assert doc.line("c", key=True) == 3
    e = doc.error("a.b[1]", "expected a string")
    assert e.one_line() == "f.yaml:2: a.b[1]: expected a string"


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 18, 10 ** 18),
                     st.floats(allow_nan=False, width=64),
                     st.text(alphabet="abcxyz _-", min_size=1, max_size=8))
_data = st.recursive(_scalars, lambda kids: st.one_of(
    st.lists(kids, max_size=5), st.dictionaries(st.text("abkz_", min_size=1, max_size=4),
                                                kids, max_size=5)), max_leaves=30)


@settings(derandomize=True, database=None, max_examples=FUZZ_N, deadline=None)
@given(_data, st.sampled_from([None, True]))
def test_round_trip_against_pyyaml_dumper(data, flow):
    text = yaml.safe_dump({"root": data}, default_flow_style=flow)
    assert parse_yaml(text).data == {"root": data}
