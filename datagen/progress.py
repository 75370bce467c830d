"""The progress protocol: the lines a background job prints for the Blender add-on, and their parser.

One module for everyone who speaks it: datagen's render coordinator and CLI write the lines,
``core``'s CLI writes them (``--progress-lines``), and the add-on (``blender_addon/jobs.py``)
parses a job's log with :func:`parse_progress` and :func:`parse_error`. It imports the standard
library only, because Blender's own Python runs it inside the add-on. The lines, one each, on
stdout or stderr, flushed::

    NS_PROGRESS <done> <total> <message...>     total is ? (or 0) when unknown
    NS_ERROR <message...>                         the error to show if the job fails

``done`` and ``total`` are decimal numbers (integers as integers, fractions exactly as Python's
``repr`` writes them); the message is one line: :func:`progress_line` and :func:`error_line`
turn every run of whitespace in it (newlines and tabs included) into one space, so
``parse_progress(progress_line(d, t, m))`` gives back ``d``, ``t`` and that normalised message.

A child prints them when the environment has :data:`PROTOCOL_ENV` set to a non-empty value (the
add-on sets it in every child, :func:`protocol_requested`), or when asked on its command line
(``--progress-lines`` in both CLIs). Besides the protocol the parser understands tqdm bars
(``desc:  45%|####   | 9/20 [00:01<00:02, 8.1it/s]``, k/M suffixes) and the one-line errors of
our CLIs and argparse (``error: <file>: <problem>``, ``prog: error: ...``), so a child that does
not speak the protocol still shows progress and its error.
"""

from __future__ import annotations

import math
import numbers
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass

PROGRESS_TAG = "NS_PROGRESS"
ERROR_TAG = "NS_ERROR"
#: Set in a child's environment (to :data:`PROTOCOL_VERSION`) to ask it for protocol lines.
PROTOCOL_ENV = "NS_PROGRESS_PROTOCOL"
PROTOCOL_VERSION = "1"


@dataclass(frozen=True)
class Progress:
    """``done`` of ``total`` units (total None when unknown) and what is being done."""

    done: float
    total: float | None
    message: str = ""

    @property
    def fraction(self) -> float | None:
        if not self.total:
            return None
        return max(0.0, min(1.0, self.done / self.total))


def protocol_requested(environ: Mapping[str, str] | None = None) -> bool:
    """Whether this process was asked for protocol lines (:data:`PROTOCOL_ENV` is set and not
    empty in ``environ``, default ``os.environ``)."""
    return bool((os.environ if environ is None else environ).get(PROTOCOL_ENV))


def _one_line(message: object) -> str:
    return " ".join(str(message).split())


def _format_number(x: float) -> str:
    if isinstance(x, numbers.Integral):
        return str(int(x))
    f = float(x)
    if not math.isfinite(f):
        raise ValueError(f"progress counts must be finite, got {x!r}")
    return str(int(f)) if f.is_integer() else repr(f)


def progress_line(done: float, total: float | None, message: object = "") -> str:
    """``NS_PROGRESS <done> <total> <message>``: one line, no newline at the end.

    ``total`` None (or not finite) is written ``?``; ``done`` must be finite.
    """
    unknown = total is None or (
        not isinstance(total, numbers.Integral) and not math.isfinite(float(total))
    )
    t = "?" if unknown else _format_number(total)
    return f"{PROGRESS_TAG} {_format_number(done)} {t} {_one_line(message)}".rstrip()


def error_line(message: object) -> str:
    """``NS_ERROR <message>``: one line, no newline at the end."""
    return f"{ERROR_TAG} {_one_line(message)}".rstrip()


_NUMBER = r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?"
_NS_RE = re.compile(
    rf"{PROGRESS_TAG}\s+(?P<done>{_NUMBER})\s+(?P<total>\?|{_NUMBER})(?:\s+(?P<msg>.*))?$"
)
# tqdm's default bar: "[desc: ]NN%|bar| n/total [elapsed<remaining, rate]". n and total may carry
# unit-scale suffixes (k, M, G) with unit_scale=True.
_TQDM_RE = re.compile(
    r"(?:(?P<desc>[^|\r\n]*?):\s*)?(?P<pct>\d{1,3})%\|[^|]*\|\s*"
    r"(?P<n>\d+(?:\.\d+)?[kMGT]?)/(?P<total>\d+(?:\.\d+)?[kMGT]?)"
)
_SCALE = {"": 1.0, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}


def _scaled(s: str) -> float:
    if s and s[-1] in _SCALE:
        return float(s[:-1]) * _SCALE[s[-1]]
    return float(s)


_TAG_RE = re.compile(rf"(?P<tag>{PROGRESS_TAG}|{ERROR_TAG})(?=\s|$)")


def _first_tag(line: str) -> re.Match[str] | None:
    # The first protocol tag in a line says what the line is, so a message may quote the other
    # tag: ``NS_ERROR ... NS_PROGRESS 1 2 ...`` is an error, never progress.
    return _TAG_RE.search(line)


def parse_progress(line: str) -> Progress | None:
    """A :class:`Progress` from one output line, or None when the line reports no progress.

    Accepts protocol lines anywhere in the line (a logger may prefix them) and tqdm bars. A total
    of ``?``, 0 or less is unknown (None).
    """
    tag = _first_tag(line)
    if tag is not None:
        m = _NS_RE.match(line[tag.start() :].strip()) if tag["tag"] == PROGRESS_TAG else None
        if m:
            total = None if m["total"] == "?" else float(m["total"])
            return Progress(
                float(m["done"]), total if total and total > 0 else None, (m["msg"] or "").strip()
            )
        return None
    m = _TQDM_RE.search(line)
    if m:
        total = _scaled(m["total"])
        return Progress(_scaled(m["n"]), total if total > 0 else None, (m["desc"] or "").strip())
    return None


def parse_error_tag(line: str) -> str | None:
    """The message of an ``NS_ERROR`` line (anywhere in the line), or None. A bare ``NS_ERROR``
    gives ``"error"``."""
    tag = _first_tag(line)
    if tag is None or tag["tag"] != ERROR_TAG:
        return None
    return line[tag.end() :].strip() or "error"


_CLI_ERROR_RE = re.compile(r"^(?:[\w.\- ]+: )?error: (?P<msg>.+)$")


def parse_error(line: str) -> str | None:
    """The error a line reports, or None: ``NS_ERROR <message>`` (:func:`parse_error_tag`), or
    the one-line errors of our CLIs and argparse (``error: <file>: <problem>``,
    ``prog: error: <message>``)."""
    tag = _first_tag(line)
    if tag is not None:
        return parse_error_tag(line)  # a protocol line: an error only if it says so
    m = _CLI_ERROR_RE.match(line.strip())
    return m["msg"].strip() if m else None


__all__ = [
    "ERROR_TAG",
    "PROGRESS_TAG",
    "PROTOCOL_ENV",
    "PROTOCOL_VERSION",
    "Progress",
    "error_line",
    "parse_error",
    "parse_error_tag",
    "parse_progress",
    "progress_line",
    "protocol_requested",
]
