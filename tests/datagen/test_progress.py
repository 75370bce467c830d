"""The progress protocol (``datagen.progress``): format and parse round-trip, and what it imports.

The parsing of foreign output (tqdm bars, CLI error lines) is tested with the add-on's job runner
in tests/addon/test_jobs.py; here the lines we write ourselves.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from datagen import progress as P

ROOT = Path(__file__).resolve().parents[2]

MESSAGES = [
    ("render", "render"),
    ("", ""),
    ("two\nlines  here", "two lines here"),
    ("tab\tseparated\r\nand CRLF\r", "tab separated and CRLF"),
    ("  padded  ", "padded"),
    ("unicode: Stühle — 椅子 ✓", "unicode: Stühle — 椅子 ✓"),
    ("line\u2028separator\x85NEL\x0bVT\x0cFF", "line separator NEL VT FF"),
    ("NS_PROGRESS 9 9 inside a message", "NS_PROGRESS 9 9 inside a message"),
    ("chair/000007 complete, 3.1 views/s", "chair/000007 complete, 3.1 views/s"),
]
COUNTS = [
    (0, 2),
    (3, 10),
    (1.5, 4),  # fractional done
    (0.1, 0.3),
    (1e-05, 1),
    (2.5e20, 1e21),
    (123456789012345678, 123456789012345679),  # integers stay exact (no %g rounding)
    (7, None),  # unknown total
    (1.25, None),
    (-1, 5),
]


@pytest.mark.parametrize(("done", "total"), COUNTS)
@pytest.mark.parametrize(("message", "normalised"), MESSAGES)
def test_progress_line_round_trips(
    done: float, total: float | None, message: str, normalised: str
) -> None:
    line = P.progress_line(done, total, message)
    assert "\n" not in line and "\r" not in line and len(line.splitlines()) == 1
    p = P.parse_progress(line)
    assert p == P.Progress(float(done), None if total is None else float(total), normalised)
    assert type(p.done) is float
    if isinstance(done, int):
        assert line.split()[1] == str(done)  # integers are written exactly, not rounded as by %g
    # What a reader of the log gets back, also behind a logger's prefix.
    assert P.parse_progress(f"[worker 2] {line}") == p


def test_progress_line_format() -> None:
    assert P.progress_line(0, 2, "render") == "NS_PROGRESS 0 2 render"
    assert P.progress_line(2, 5, "two\nlines  here") == "NS_PROGRESS 2 5 two lines here"
    assert P.progress_line(1, None) == "NS_PROGRESS 1 ?"
    assert P.progress_line(3.0, 4.0, "x") == "NS_PROGRESS 3 4 x"  # integral floats as integers
    assert P.progress_line(1.5, float("inf"), "x") == "NS_PROGRESS 1.5 ? x"
    assert P.progress_line(1234567, 2000000) == "NS_PROGRESS 1234567 2000000"
    assert P.progress_line(2, 0, "x") == "NS_PROGRESS 2 0 x"
    assert P.parse_progress(P.progress_line(2, 0, "x")) == P.Progress(2, None, "x")  # 0: unknown
    with pytest.raises(ValueError, match="finite"):
        P.progress_line(math.nan, 3)
    import numpy as np

    assert P.progress_line(np.int64(5), np.int64(8), "numpy") == "NS_PROGRESS 5 8 numpy"
    assert P.progress_line(np.float32(0.5), 1) == "NS_PROGRESS 0.5 1"


@pytest.mark.parametrize(("message", "normalised"), [m for m in MESSAGES if m[1]])
def test_error_line_round_trips(message: str, normalised: str) -> None:
    line = P.error_line(message)
    assert len(line.splitlines()) == 1 and line.startswith("NS_ERROR ")
    assert P.parse_error_tag(line) == P.parse_error(line) == normalised
    assert P.parse_progress(line) is None


def test_error_lines() -> None:
    assert P.error_line("") == "NS_ERROR"
    assert P.parse_error_tag("NS_ERROR") == "error"
    assert P.parse_error_tag("NS_ERRORS 1") is None
    assert P.parse_error_tag("error: x: y") is None
    assert P.parse_error("error: x: y") == "x: y"  # our CLIs' one-line errors, without the tag
    assert P.parse_error(
        "python -m datagen render: error: argument --views: must be at least 1"
    ) == ("argument --views: must be at least 1")
    assert P.parse_progress("NS_PROGRESS_PROTOCOL=1") is None
    # The first tag says what a line is: either may quote the other.
    assert P.parse_progress("NS_PROGRESS 1 2 NS_ERROR quoted") == P.Progress(
        1, 2, "NS_ERROR quoted"
    )
    assert P.parse_error("NS_PROGRESS 1 2 NS_ERROR quoted") is None
    assert P.parse_error("NS_PROGRESS 1 2 error: x") is None
    assert P.parse_error("NS_ERRORS then NS_ERROR real") == "real"


def test_protocol_requested() -> None:
    assert P.protocol_requested({P.PROTOCOL_ENV: P.PROTOCOL_VERSION})
    assert not P.protocol_requested({})
    assert not P.protocol_requested({P.PROTOCOL_ENV: ""})


def test_the_module_is_stdlib_only() -> None:
    # Blender's own Python runs it inside the add-on: nothing but the standard library may load.
    code = (
        f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); before = set(sys.modules); "
        "import datagen.progress; print(json.dumps(sorted(set(sys.modules) - before)))"
    )
    r = subprocess.run(
        [sys.executable, "-I", "-c", code], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    loaded = json.loads(r.stdout)
    foreign = [
        m
        for m in loaded
        if m.split(".")[0] not in sys.stdlib_module_names and m.split(".")[0] != "datagen"
    ]
    assert not foreign, foreign
    assert set(m for m in loaded if m.startswith("datagen")) == {"datagen", "datagen.progress"}
