"""Fuzz ``sewtwin plan`` with mutants of the hat cell (issue 12).

Each case mutates the shipped hat cell, either its structure (a value replaced by something
odd, a key removed or added, a list emptied or doubled, a number scaled) or its text (a line
doubled or dropped, junk typed in, the file cut short, a number token replaced), runs the
CLI's ``main`` in-process and checks the contract of tests/_contract.py: exit 0 with a whole
trajectory file, or exit 2 with exactly one line naming the cell file, its line and the
field, and nothing written. Fixed seed (derandomize); SEWTWIN_FUZZ_EXAMPLES=N for more.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _contract import assert_contract, examples, field_paths, run_cli, written
from sewtwin.cell import BUILTIN_HAT

HAT_TEXT = BUILTIN_HAT.read_text()
HAT = yaml.safe_load(HAT_TEXT)

ODD_VALUES = [0, -1, 1e-9, 1e-300, 1e300, -1e300, math.nan, math.inf, -math.inf, 10 ** 30,
              "", "abc", [], {}, None, True, [1, 2], {"a": 1}, "-pi/2", "pi*1e308", "1/0",
              "x" * 500, "-" * 3000 + "pi", "0+" * 2000 + "0", [[0.0, 0.0, 0.0]] * 3,
              {"hold_rad": [0, 0]}, {"velocity": {"start_rad": [0, 0],
                                                  "rate_rad_per_s": [100, 0]}}]
ODD_TOKENS = ["1" + "0" * 400, "1" + "0" * 5000, "1e-4", ".nan", "0x1F", "-" * 50 + "pi",
              "&a [*a]", "*nope", "!!python/object:os.system", "{", "]", "'", "1e-9",
              "1.0e+300", "-3.0", "~", "yes", "0o17", "<<: *x"]
SCALES = [1e-12, 1e-3, -1.0, 0.0, 10.0, 1e6, 1e12]
SETTINGS = settings(derandomize=True, database=None, deadline=None,
                    max_examples=examples(90),
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


ALL_PATHS = [p for p in field_paths(HAT) if p]


def _copy(x):
    return yaml.safe_load(yaml.safe_dump(x))


def _mutate_structure(data: st.DataObject) -> str:
    doc = _copy(HAT)
    path = data.draw(st.sampled_from(ALL_PATHS), label="path")
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    op = data.draw(st.sampled_from(["replace", "delete", "unknown", "double", "empty",
                                    "scale", "wrap"]), label="op")
    value = parent[key]
    if op == "replace":
        parent[key] = data.draw(st.one_of(st.sampled_from(ODD_VALUES),
                                          st.floats(allow_nan=False, width=64),
                                          st.integers(-10 ** 6, 10 ** 6)), label="value")
    elif op == "delete":
        del parent[key]
    elif op == "unknown" and isinstance(value, dict):
        value[data.draw(st.sampled_from(["bogus", "point_m", "hold", "name_", "kind"]))] = 1
    elif op == "double" and isinstance(value, list):
        value.extend(value[-3:] * data.draw(st.integers(1, 3)))
    elif op == "empty" and isinstance(value, (list, dict)):
        parent[key] = type(value)()
    elif op == "scale":
        parent[key] = _scaled(value, data.draw(st.sampled_from(SCALES), label="scale"))
    else:
        parent[key] = [value] if data.draw(st.booleans()) else {"x": value}
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def _scaled(v, f):
    if isinstance(v, bool) or v is None:
        return v
    if isinstance(v, (int, float)):
        return v * f
    if isinstance(v, list):
        return [_scaled(x, f) for x in v]
    if isinstance(v, dict):
        return {k: _scaled(x, f) for k, x in v.items()}
    return v


def _mutate_text(data: st.DataObject) -> str:
    lines = HAT_TEXT.splitlines(keepends=True)
    i = data.draw(st.integers(0, len(lines) - 1), label="line")
    op = data.draw(st.sampled_from(["dup", "drop", "junk", "cut", "indent", "token"]),
                   label="op")
    if op == "dup":
        lines.insert(i, lines[i])
    elif op == "drop":
        del lines[i]
    elif op == "junk":
        junk = data.draw(st.text(alphabet=":{}[]&*!|>'\"%@`#,-? \t\n\\x0aé\x00",
                                 min_size=1, max_size=6), label="junk")
        pos = data.draw(st.integers(0, len(lines[i])), label="pos")
        lines[i] = lines[i][:pos] + junk + lines[i][pos:]
    elif op == "cut":
        text = "".join(lines)
        return text[:data.draw(st.integers(0, len(text)), label="cut")]
    elif op == "indent":
        lines[i] = " " * data.draw(st.integers(1, 3)) + lines[i]
    else:
        words = lines[i].split(" ")
        j = data.draw(st.integers(0, len(words) - 1), label="word")
        words[j] = data.draw(st.sampled_from(ODD_TOKENS), label="token")
        lines[i] = " ".join(words)
    return "".join(lines)


def _check_plan(text: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        cell, out = d / "cell.yaml", d / "t.json"
        cell.write_text(text, encoding="utf-8", errors="surrogateescape")
        rc, err, _ = run_cli(["plan", cell, "--out", out], seconds=180)
        line = assert_contract(rc, err, command="plan", files=[cell])
        if line is None:
            doc = json.loads(out.read_text())
            assert len(doc["columns"]["t"]) >= 2 and written(d, keep={"cell.yaml"}) == {"t.json"}
        else:
            assert written(d, keep={"cell.yaml"}) == set(), line


@SETTINGS
@given(st.data())
def test_fuzz_plan_structure_mutants(data):
    _check_plan(_mutate_structure(data))


@SETTINGS
@given(st.data())
def test_fuzz_plan_text_mutants(data):
    _check_plan(_mutate_text(data))


# ------------------------------------------------------- the cell as the twin reads it
TWIN_PATHS = [p for p in ALL_PATHS if p[0] in ("arm", "template", "T_world_temp")]


@settings(derandomize=True, database=None, deadline=None, max_examples=examples(40),
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.data())
def test_fuzz_twin_fields_load_in_the_twin_or_one_line(data):
    """Mutants of arm.*, template.* and T_world_temp, loaded as simulate does."""
    from sewtwin.errors import ConfigError, PlanningError, ReachabilityError
    from sewtwin.cell import load_cell
    from sewtwin.plan import plan_cell
    from sewtwin.plan_checks import located
    from sewtwin.sim.ik import solve_path
    from sewtwin.sim.scene import Scene

    from _contract import time_bound

    doc = _copy(HAT)
    path = data.draw(st.sampled_from(TWIN_PATHS), label="path")
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    parent[path[-1]] = data.draw(st.one_of(st.sampled_from(ODD_VALUES),
                                           st.floats(-5, 5), st.sampled_from(
                                               ["builtin:nope.urdf", "tool0", "/dev/null",
                                                "builtin:../urdf/x.urdf"])), label="value")
    with tempfile.TemporaryDirectory() as d:
        cell = Path(d) / "cell.yaml"
        cell.write_text(yaml.safe_dump(doc, sort_keys=False))
        try:
            with time_bound(180):
                c = load_cell(cell)
                traj = plan_cell(c)
                with located(c), Scene(c) as sc:
                    solve_path(sc, traj.T_world_needle[:8], traj.segment[:8],
                               home=c.arm.home, t=traj.t[:8])
        except (ConfigError, PlanningError) as e:
            line = e.one_line()
            assert "\n" not in line and "np.float" not in line, line
            if not isinstance(e, ReachabilityError):
                assert line.startswith(f"{cell}:") and line[len(str(cell)) + 1].isdigit(), line
