"""Property-based tests of the case reader (issue 29): any mutated or truncated case file is
refused with the project's one-line `CaseError` (exit 2 through the CLI), never a traceback.

The mutations start from the real case files in cases/: truncation at a random byte offset,
random bytes inserted anywhere (broken UTF-8 too), deleted and duplicated lines, and values
replaced by random numbers, strings, booleans, arrays, tables and broken TOML. The reader is
`load_case` in-process, as the CLI calls it, then the scene's geometry (`Case.build`, whose
errors the CLI also reports as input errors) where the scene is small enough to build in a
moment. 600 examples, the same ones every run (derandomized): about 10 s.
"""

from __future__ import annotations

import math
import tempfile
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jisph._cases import CASES_DIR, DEFAULTS, CaseError, load_case

SOURCES = {p.name: p.read_bytes() for p in sorted(CASES_DIR.glob("*.toml")) if p != DEFAULTS}
BUILD_BELOW = 6000  # particles (estimated): larger mutated scenes are only loaded
TMP = Path(tempfile.mkdtemp(prefix="jisph_case_fuzz_"))

numbers = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, -1, 1e-9, 1e9, 0.5, 1e-300, 2**63]))
toml_values = st.one_of(
    numbers.map(lambda v: repr(v) if not isinstance(v, float) or math.isfinite(v)
                else {"nan": "nan", "inf": "inf", "-inf": "-inf"}[repr(v)]),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(max_size=12).map(lambda s: '"' + s.replace("\\", "").replace('"', "") + '"'),
    st.lists(numbers.filter(lambda v: not isinstance(v, float) or math.isfinite(v)),
             max_size=3).map(lambda v: "[" + ", ".join(map(repr, v)) + "]"),
    st.sampled_from(["{}", "{ x0 = 0.1 }", "[[0.0, 0.0], [1.0]]", "[", "{", "'", '"""', "=",
                     "[ { shape = 'triangle' } ]", "[ { x0 = 0.0, x1 = 1.0, level = 9.0 } ]",
                     "1979-05-27", "0x10", "+inf", "-nan", "[[1, 2], 'a']"]),
    st.text(max_size=8),  # anything at all, also bare words
)


@st.composite
def mutated(draw):
    name = draw(st.sampled_from(sorted(SOURCES)))
    data = SOURCES[name]
    kind = draw(st.sampled_from(["truncate", "bytes", "delete", "duplicate", "value", "value",
                                 "value"]))
    if kind == "truncate":
        return name, data[:draw(st.integers(0, len(data)))]
    if kind == "bytes":  # any bytes at any offset: broken UTF-8, NUL, control characters
        k = draw(st.integers(0, len(data)))
        return name, data[:k] + draw(st.binary(min_size=1, max_size=4)) + data[k:]
    lines = data.split(b"\n")
    if kind in ("delete", "duplicate"):
        for _ in range(draw(st.integers(1, 3))):
            k = draw(st.integers(0, len(lines) - 1))
            lines[k:k + 1] = [] if kind == "delete" else [lines[k], lines[k]]
        return name, b"\n".join(lines)
    assignments = [k for k, line in enumerate(lines) if b"=" in line
                   and not line.lstrip().startswith(b"#")]
    for _ in range(draw(st.integers(1, 2))):
        k = draw(st.sampled_from(assignments))
        key = lines[k].split(b"=", 1)[0]
        lines[k] = key + b"= " + draw(toml_values).encode("utf-8", "surrogatepass")
    return name, b"\n".join(lines)


def _particles(case) -> float:
    """A rough count: the fluid blocks' and the channel outline's (walls at full height)."""
    g, dr = case["geometry"], case.dr
    area = sum((f["x1"] - f["x0"]) * f["level"] for f in g["fluid"])
    return area / dr / dr + 3 * (g["x_end"] - g["x_start"] + 2 * g["wall_height"]) / dr


@settings(max_examples=600, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(mutated())
def test_mutated_case_files_give_one_line_case_errors(sample):
    name, data = sample
    path = TMP / name
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # GeometryWarning: the CLI prints them, not errors
            case = load_case(path)
            if _particles(case) < BUILD_BELOW:
                case.build()
    except CaseError as e:
        msg = str(e)
        assert msg and "\n" not in msg, msg
        assert "Traceback" not in msg
    # anything else propagates: a traceback is the failure


def test_a_truncated_case_file_exits_2_through_the_cli(tmp_path, capsys):
    """The CLI's entry point: a case file cut inside its [geometry] table is one error line and
    exit code 2, nothing written."""
    from jisph.__main__ import main

    data = SOURCES["ozmen_cagatay_2014.toml"]
    cut = tmp_path / "cut.toml"
    cut.write_bytes(data[:data.index(b"fluid") + 9])
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        main(["run", str(cut), "--out", str(out), "--quiet"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jisph: error: ") and "cut.toml" in err[0], err
    assert not out.exists()
