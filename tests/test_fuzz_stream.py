"""Fuzzed trajectory files through `sewtwin stream --mock`: the contract holds for every one.

Each case mutates one column of a good trajectory (CSV or JSON): a value replaced by NaN, inf,
1e300, a string, a bool, a huge time, a column cut short or turned into a number. Contract:
exit 0 (it streamed), 1 (a fault stopped it) or 2 with exactly one error line
``sewtwin stream: error: ...``; never a traceback, never a hang (simulated time, so a case
costs CPU only). A few dozen cases by default; SEWTWIN_FUZZ_EXAMPLES=N runs N.
"""

import json
import os

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sewtwin.cli import main
from sewtwin.drivers.testing import sine_trajectory

EXAMPLES = int(os.environ.get("SEWTWIN_FUZZ_EXAMPLES", "30"))
COLUMNS = ["t", "u", "sewing", "px", "x", "qw", "theta1", "feed", "needle_rate", "q1", "q6"]
BAD = [float("nan"), float("inf"), 1e300, -1e300, "abc", True, None, 1e6, -5.0, 0.0]


@settings(max_examples=EXAMPLES, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture,
                                 HealthCheck.too_slow])
@given(fmt=st.sampled_from(["csv", "json"]), column=st.sampled_from(COLUMNS),
       row=st.integers(0, 10), bad=st.sampled_from(BAD),
       shape=st.sampled_from(["value", "short", "scalar"]))
def test_fuzzed_trajectory_files_keep_the_cli_contract(tmp_path_factory, capsys, fmt, column,
                                                       row, bad, shape):
    d = tmp_path_factory.mktemp("fz")
    path = d / f"t.{fmt}"
    sine_trajectory(1.0, amplitude=0.05, T=0.1).write(path)
    if fmt == "json":
        doc = json.loads(path.read_text())
        col = doc["columns"][column]
        if shape == "short":
            doc["columns"][column] = col[:-3]
        elif shape == "scalar":
            doc["columns"][column] = bad if not isinstance(bad, float) or bad == bad else 1.0
        else:
            col[row] = bad if not (isinstance(bad, float) and bad != bad) else "nan"
        text = json.dumps(doc).replace("Infinity", "1e999")
        path.write_text(text)
    else:
        lines = path.read_text().splitlines()
        head = lines[0].split(",")
        k = head.index(column)
        cells = lines[1 + row].split(",")
        cells[k] = "" if shape == "short" else str(bad)
        lines[1 + row] = ",".join(cells)
        path.write_text("\n".join(lines) + "\n")
    code = main(["stream", str(path), "--mock", "--mock-clock", "sim", "--no-progress"])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err and "Traceback" not in cap.out
    assert code in (0, 1, 2)
    if code == 2:
        errs = [ln for ln in cap.err.splitlines() if ln.startswith("sewtwin stream: error:")]
        assert len(errs) == 1, cap.err
        assert "\n" not in errs[0]
