"""Numbers in configuration files: angle expressions and magnitude caps.

Angle fields (``*_rad``, ``*_rad_per_s``) accept a number or a short expression of numbers
and ``pi`` with ``+ - * /`` and parentheses (``-pi/2``, ``50/360*pi``). The expression is at
most :data:`MAX_EXPR_CHARS` characters and is evaluated by a small parser here (never by
Python's ``eval`` or ``ast``, whose recursion a long ``----pi`` or ``0+0+...+0`` exhausts).

Every number must be finite. A length (a field whose key ends in ``_m``) is at most
:data:`MAX_LENGTH_M` in magnitude and any other number at most :data:`MAX_MAGNITUDE`: a
sewing cell is not a kilometre across, and larger values only overflow the geometry
(``[1.0e+300, 0, 1.0e+300]`` squares to infinity).
"""

from __future__ import annotations

import math
import re

__all__ = ["eval_angle", "magnitude_cap", "MAX_EXPR_CHARS", "MAX_LENGTH_M", "MAX_MAGNITUDE"]

MAX_EXPR_CHARS = 100
MAX_LENGTH_M = 1000.0
MAX_MAGNITUDE = 1e9

_TOKEN = re.compile(r"\s*(?:(\d+\.?\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?)|(pi)|([-+*/()]))")


def eval_angle(text: str) -> float:
    """Value of an angle expression such as ``-pi/2`` or ``50/360*pi`` (rad).

    Parameters
    ----------
    text : str
        Numbers, ``pi``, ``+ - * /`` and parentheses; at most :data:`MAX_EXPR_CHARS`
        characters.

    Returns
    -------
    float
        May be inf or nan (``1e999``, ``1e308*10``); the caller checks finiteness.

    Raises
    ------
    ValueError
        Too long, or not such an expression (including division by zero).
    """
    text = text.strip()
    if len(text) > MAX_EXPR_CHARS:
        raise ValueError(f"longer than {MAX_EXPR_CHARS} characters")
    tokens: list = []
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            raise ValueError(f"unexpected {text[pos:pos + 10]!r}")
        num, pi, op = m.groups()
        tokens.append(float(num) if num else math.pi if pi else op)
        pos = m.end()
    if not tokens:
        raise ValueError("empty expression")
    value, i = _expr(tokens, 0)
    if i != len(tokens):
        raise ValueError(f"unexpected {tokens[i]!r}")
    return value


# Recursive descent; the depth is bounded by MAX_EXPR_CHARS (each level eats a token).
def _expr(tok: list, i: int) -> tuple[float, int]:
    v, i = _term(tok, i)
    while i < len(tok) and tok[i] in ("+", "-"):
        op = tok[i]
        w, i = _term(tok, i + 1)
        v = v + w if op == "+" else v - w
    return v, i


def _term(tok: list, i: int) -> tuple[float, int]:
    v, i = _unary(tok, i)
    while i < len(tok) and tok[i] in ("*", "/"):
        op = tok[i]
        w, i = _unary(tok, i + 1)
        if op == "*":
            v = v * w
        elif w == 0.0:
            raise ValueError("division by zero")
        else:
            v = v / w
    return v, i


def _unary(tok: list, i: int) -> tuple[float, int]:
    if i >= len(tok):
        raise ValueError("expression ends early")
    t = tok[i]
    if t in ("+", "-"):
        v, i = _unary(tok, i + 1)
        return (-v if t == "-" else v), i
    if t == "(":
        v, i = _expr(tok, i + 1)
        if i >= len(tok) or tok[i] != ")":
            raise ValueError("missing ')'")
        return v, i + 1
    if isinstance(t, float):
        return t, i + 1
    raise ValueError(f"unexpected {t!r}")


def magnitude_cap(path: str) -> tuple[float, str]:
    """The largest magnitude allowed for the number at field ``path``, and its unit.

    ``segments[0].points_m[3][1]`` and ``process.stitch_length_m`` are lengths
    (:data:`MAX_LENGTH_M`, ``"m"``); every other field gets :data:`MAX_MAGNITUDE` (``""``).
    """
    key = path.rsplit(".", 1)[-1].split("[", 1)[0]
    if key.endswith("_m"):
        return MAX_LENGTH_M, "m"
    return MAX_MAGNITUDE, ""
