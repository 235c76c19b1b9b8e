"""The one safe YAML reader of sewtwin: every YAML file sewtwin reads goes through here.

:func:`load_yaml` reads a file once, under caps that are checked before the work they bound,
and returns a :class:`YamlDoc`: the plain data (dict, list, str, int, float, bool, None) and
the line of every field path, so a validator can raise
``cell.yaml:42: segments[0].points_m[3]: expected 3 numbers, got 2``.

The document is parsed once into events (libyaml's parser when PyYAML has it, else PyYAML's
pure-Python one), composed here into a node tree without recursion, and constructed from that
tree. Nothing but plain data is ever built (no Python objects, no custom tags).

Caps (each is a keyword argument of :func:`load_yaml`; the defaults are documented in
docs/input.md):

``MAX_BYTES`` = 4 MiB (about 100,000 seam points written one per line)
    File size, checked with ``stat`` before reading and again while reading (a pipe or a
    device that reports no size cannot feed more).
``MAX_DEPTH`` = 50
    Nesting of mappings and lists, counting the depth an alias expands to.
``MAX_NODES`` = 1,000,000
    Nodes after alias expansion (an alias counts as the whole subtree it names), so an
    alias bomb is refused as soon as it would pass the cap; an alias inside the node it
    names (``loop: &a [*a]``) is refused as recursive.
``MAX_INT_DIGITS`` = 20
    Digits of an integer; write larger or smaller values as floats (``1.0e+30``).

Scalars resolve by the YAML 1.2 core schema: ``1e-4``, ``1.0e+3``, ``.5`` and ``.inf`` are
floats, ``true``/``false`` (any case variant of the spec) are booleans, ``~``/``null`` and an
empty value are null, ``0x1F`` and ``0o17`` are integers; ``yes``, ``no``, ``on``, ``off``,
``0755``-style octals and sexagesimals of YAML 1.1 are not special (``0755`` is 755). Quoted
scalars are strings. The standard tags ``!!str``, ``!!int``, ``!!float``, ``!!bool``,
``!!null``, ``!!seq`` and ``!!map`` are honoured, others refused. Merge keys (``<<: *base``)
work; keys written out in the mapping win over merged ones. A key written twice in one
mapping is refused with both lines. One document per file.

Field paths: ``""`` is the whole document, ``a.b`` a key of a mapping, ``a[0]`` a list item.
``lines[path]`` is the 1-based line where the value at ``path`` starts and
``lines[path + ":key"]`` the line of its key (for "unknown key" messages).

Example
-------
>>> doc = load_yaml("cell.yaml", what="cell")            # doctest: +SKIP
>>> raise doc.error("process.sampling_time_s", "expected a number > 0, got -1")  # doctest: +SKIP
"""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from sewtwin.errors import ConfigError

__all__ = ["YamlDoc", "load_yaml", "parse_yaml", "field_line", "MAX_BYTES", "MAX_DEPTH",
           "MAX_NODES", "MAX_INT_DIGITS"]

MAX_BYTES = 4 * 1024 * 1024
MAX_DEPTH = 50
MAX_NODES = 1_000_000
MAX_INT_DIGITS = 20

_TAG = "tag:yaml.org,2002:"
_NULL = re.compile(r"^(?:~|null|Null|NULL|)$")
_BOOL = {"true": True, "True": True, "TRUE": True, "false": False, "False": False,
         "FALSE": False}
_INT10 = re.compile(r"^([-+]?)([0-9]+)$")
_INT8 = re.compile(r"^0o([0-7]+)$")
_INT16 = re.compile(r"^0x([0-9a-fA-F]+)$")
_FLOAT = re.compile(r"^[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?$")
_INF = re.compile(r"^([-+]?)\.(?:inf|Inf|INF)$")
_NAN = re.compile(r"^\.(?:nan|NaN|NAN)$")
_NUMERIC_START = frozenset("-+.0123456789")
_SCALAR_TAGS = frozenset((None, "!") + tuple(_TAG + t for t in ("str", "int", "float", "bool",
                                                                  "null")))
_KEY_NOT_PLAIN = "a mapping key must be a plain value, not a mapping or a list"


def field_line(lines: Mapping[str, int], path: str, *, key: bool = False) -> int | None:
    """The line of ``path`` in a line map, falling back to its nearest parent that has one.

    Parameters
    ----------
    lines : mapping of str to int
        A :attr:`YamlDoc.lines` map.
    path : str
        Field path such as ``segments[0].points_m[3]`` (``""``: the document).
    key : bool
        Prefer the line of the key (``path + ":key"``) over the line of the value.

    Returns
    -------
    int or None
        1-based line, or None when neither the path nor any parent is in the map.
    """
    if key and path + ":key" in lines:
        return lines[path + ":key"]
    p = path
    while True:
        line = lines.get(p)
        if line is not None or not p:
            return line
        # strip the last ".key" or "[i]" (whichever ends the path)
        cut = max(p.rfind("."), p.rfind("["))
        p = p[:cut] if cut > 0 else ""


@dataclass(frozen=True)
class YamlDoc:
    """One parsed YAML file.

    Attributes
    ----------
    data : dict, list, str, int, float, bool or None
        The document as plain Python data (None for an empty file).
    lines : dict of str to int
        Field path -> 1-based line (see the module docstring for the path syntax).
    file : Path or None
        The file it was read from.
    """

    data: Any
    lines: dict = field(default_factory=dict)
    file: Path | None = None

    def line(self, path: str, *, key: bool = False) -> int | None:
        """1-based line of the field ``path`` (or of its nearest parent); see :func:`field_line`."""
        return field_line(self.lines, path, key=key)

    def error(self, path: str, message: str, *, key: bool = False) -> ConfigError:
        """A :class:`ConfigError` at field ``path``: ``file:line: path: message``.

        Returned, not raised: ``raise doc.error("a.b", "expected a number, got 'x'")``.
        """
        return ConfigError(message, file=self.file, line=self.line(path, key=key),
                           field=path or None)


def load_yaml(path, what: str = "YAML", *, max_bytes: int = MAX_BYTES,
              max_depth: int = MAX_DEPTH, max_nodes: int = MAX_NODES) -> YamlDoc:
    """Read and parse one YAML file safely, once.

    Parameters
    ----------
    path : str or path-like
        The file.
    what : str
        What the file is, for messages: ``"cell"`` gives "cannot read cell file: ...".
    max_bytes, max_depth, max_nodes : int
        Caps (module docstring); exceeding one is a :class:`ConfigError`.

    Returns
    -------
    YamlDoc

    Raises
    ------
    sewtwin.errors.ConfigError
        Unreadable, a folder, too large, not UTF-8, a YAML syntax error, a cap exceeded, a
        duplicate key, an unsupported tag: one line ``file:line: message``.
    """
    path = Path(path)
    raw = _read_capped(path, what, max_bytes)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise ConfigError(f"not a text file (byte 0x{raw[e.start]:02x} at offset "
                          f"{e.start} is not UTF-8); expected a YAML {what} file", file=path,
                          line=line) from None
    return parse_yaml(text, file=path, max_depth=max_depth, max_nodes=max_nodes)


def parse_yaml(text: str, file=None, *, max_depth: int = MAX_DEPTH,
               max_nodes: int = MAX_NODES) -> YamlDoc:
    """Parse YAML text (already read and size-checked) into a :class:`YamlDoc`.

    Parameters
    ----------
    text : str
        The document.
    file : str or path-like, optional
        Named in errors.
    max_depth, max_nodes : int
        Caps (module docstring).
    """
    file = None if file is None else Path(file)
    root = _Composer(file, max_depth, max_nodes).compose(text)
    lines: dict[str, int] = {}
    data = None if root is None else _Builder(file, lines).build(root, "")
    return YamlDoc(data=data, lines=lines, file=file)


# ------------------------------------------------------------------------------ reading
def _read_capped(path: Path, what: str, max_bytes: int) -> bytes:
    cap = f"at most {max_bytes} bytes ({max_bytes / 1048576:.3g} MiB)"
    try:
        st = os.stat(path)
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"cannot read {what} file: it is a folder", file=path)
        if stat.S_ISREG(st.st_mode) and st.st_size > max_bytes:
            raise ConfigError(f"{what} file too large: {st.st_size} bytes ({cap})", file=path)
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)
    except FileNotFoundError:
        raise ConfigError(f"cannot read {what} file: no such file", file=path) from None
    except OSError as e:
        raise ConfigError(f"cannot read {what} file: {e.strerror or e}", file=path) from None
    if len(raw) > max_bytes:
        raise ConfigError(f"{what} file too large: more than {max_bytes} bytes ({cap})",
                          file=path)
    return raw


# ---------------------------------------------------------------------------- composing
class _Node:
    """A composed node: kind "scalar" (value str), "seq" or "map" (children list)."""

    __slots__ = ("kind", "tag", "value", "plain", "line", "anchor", "size", "height")

    def __init__(self, kind, tag, value, plain, line, anchor):
        self.kind, self.tag, self.value, self.plain = kind, tag, value, plain
        self.line, self.anchor = line, anchor
        self.size, self.height = 1, 0  # nodes after alias expansion; nesting below


def _syntax_error(file, text: str, e: yaml.YAMLError, max_depth: int) -> ConfigError:
    """One line ``file:line: YAML syntax error: problem (context)`` from a PyYAML error."""
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    line = None if mark is None else mark.line + 1
    if isinstance(e, yaml.reader.ReaderError):  # a character the YAML reader refuses
        # libyaml counts bytes of the UTF-8 text, PyYAML's reader characters
        src = text.encode("utf-8") if e.encoding != "unicode" else text
        line = src.count(b"\n" if isinstance(src, bytes) else "\n", 0, e.position) + 1
        msg = f"YAML syntax error: unacceptable character #x{e.character:04x} ({e.reason})" \
            if isinstance(e.character, int) else f"YAML syntax error: {e.reason}"
        return ConfigError(msg, file=file, line=line)
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    if "maximum nesting depth" in problem:  # libyaml's own (higher) cap, hit while scanning
        return ConfigError(f"nesting deeper than {max_depth} levels", file=file, line=line)
    context = getattr(e, "context", None)
    msg = f"YAML syntax error: {problem}" + (f" ({context})" if context else "")
    return ConfigError(" ".join(msg.split()), file=file, line=line)


class _Composer:
    """Events -> node tree, iteratively, enforcing depth, node and alias rules."""

    def __init__(self, file, max_depth: int, max_nodes: int):
        self.file, self.max_depth, self.max_nodes = file, max_depth, max_nodes

    def err(self, line, msg) -> ConfigError:
        return ConfigError(msg, file=self.file, line=line)

    def compose(self, text: str) -> _Node | None:
        loader = yaml.CSafeLoader if getattr(yaml, "__with_libyaml__", False) else yaml.SafeLoader
        try:
            return self._compose(yaml.parse(text, Loader=loader))
        except yaml.YAMLError as e:
            raise _syntax_error(self.file, text, e, self.max_depth) from None

    def _compose(self, events) -> _Node | None:
        stack: list[_Node] = []
        anchors: dict[str, _Node] = {}
        open_anchors: set[str] = set()
        root = None
        docs = 0
        total = 0
        max_depth, max_nodes = self.max_depth, self.max_nodes
        for ev in events:
            cls = type(ev)
            if cls is yaml.ScalarEvent:
                if ev.tag not in _SCALAR_TAGS:
                    raise self.err(ev.start_mark.line + 1, f"unsupported YAML tag {ev.tag!r}")
                node = _Node("scalar", ev.tag, ev.value, ev.tag is None and not ev.style,
                             ev.start_mark.line + 1, ev.anchor)
                total += 1
                if ev.anchor:
                    anchors[ev.anchor] = node
            elif cls is yaml.SequenceStartEvent or cls is yaml.MappingStartEvent:
                line = ev.start_mark.line + 1
                kind = "seq" if cls is yaml.SequenceStartEvent else "map"
                if ev.tag not in (None, "!", _TAG + kind):
                    raise self.err(line, f"unsupported YAML tag {ev.tag!r}")
                if stack and stack[-1].kind == "map" and len(stack[-1].value) % 2 == 0:
                    raise self.err(line, _KEY_NOT_PLAIN)
                if len(stack) + 1 > max_depth:
                    raise self.err(line, f"nesting deeper than {max_depth} levels")
                total += 1
                if total > max_nodes:
                    raise self._too_many(line)
                node = _Node(kind, ev.tag, [], False, line, ev.anchor)
                if ev.anchor:
                    open_anchors.add(ev.anchor)
                stack.append(node)
                continue
            elif cls is yaml.SequenceEndEvent or cls is yaml.MappingEndEvent:
                node = stack.pop()
                node.size = 1 + sum(c.size for c in node.value)
                node.height = 1 + max((c.height for c in node.value), default=0)
                if node.anchor:
                    open_anchors.discard(node.anchor)
                    anchors[node.anchor] = node
            elif cls is yaml.AliasEvent:
                line = ev.start_mark.line + 1
                if ev.anchor in open_anchors:
                    raise self.err(line, f"recursive alias *{ev.anchor}: it stands inside "
                                         f"the node it names")
                node = anchors.get(ev.anchor)
                if node is None:
                    raise self.err(line, f"undefined alias *{ev.anchor}")
                if len(stack) + node.height > max_depth:
                    raise self.err(line, f"nesting deeper than {max_depth} levels "
                                         f"(alias *{ev.anchor} expands to "
                                         f"{len(stack) + node.height})")
                total += node.size
            elif cls is yaml.DocumentStartEvent:
                docs += 1
                if docs > 1:
                    raise self.err(ev.start_mark.line + 1,
                                   "expected one YAML document, found a second one "
                                   "(remove the '---' line or split the file)")
                continue
            else:  # stream start/end, document end
                continue
            if total > max_nodes:
                raise self._too_many(node.line)
            if stack:
                parent = stack[-1]
                if parent.kind == "map" and node.kind != "scalar" \
                        and len(parent.value) % 2 == 0:
                    raise self.err(node.line, _KEY_NOT_PLAIN)
                parent.value.append(node)
            else:
                root = node
        return root

    def _too_many(self, line) -> ConfigError:
        return self.err(line, f"more than {self.max_nodes} YAML nodes (counting what every "
                              f"alias expands to)")


# --------------------------------------------------------------------------- constructing
class _Builder:
    """Node tree -> plain data and the line map (recursion bounded by the depth cap)."""

    def __init__(self, file, lines: dict):
        self.file, self.lines = file, lines

    def err(self, line, path, msg) -> ConfigError:
        return ConfigError(msg, file=self.file, line=line, field=path or None)

    def build(self, node: _Node, path: str):
        self.lines.setdefault(path, node.line)
        if node.kind == "scalar":
            return self.scalar(node, path)
        if node.kind == "seq":
            out = []
            for i, c in enumerate(node.value):
                sub = f"{path}[{i}]"
                self.lines[sub] = c.line
                out.append(self.build(c, sub))
            return out
        out = {}
        for key, knode, vnode in self.items(node, path):
            sub = f"{path}.{key}" if path else str(key)
            self.lines[sub] = vnode.line
            self.lines.setdefault(sub + ":key", knode.line)
            out[key] = self.build(vnode, sub)
        return out

    def items(self, node: _Node, path: str) -> list:
        """(key, key node, value node) of a mapping, merge keys applied, duplicates refused."""
        explicit: dict = {}
        merged: list = []
        pairs = node.value
        for k, v in zip(pairs[0::2], pairs[1::2]):
            if k.kind == "scalar" and k.plain and k.value == "<<":
                merged.append((k, v))
                continue
            key = self.scalar(k, path)
            if isinstance(key, float) and key != key:
                raise self.err(k.line, path, "a mapping key must not be NaN")
            if key in explicit:
                sub = f"{path}.{key}" if path else str(key)
                raise self.err(k.line, sub, f"duplicate key '{key}' (first at line "
                                            f"{explicit[key][1].line}); each key may appear "
                                            f"once")
            explicit[key] = (key, k, v)
        out = dict(explicit)
        for k, v in merged:
            sources = v.value if v.kind == "seq" else [v]
            for src in sources:
                if src.kind != "map":
                    raise self.err(k.line, path, "expected a mapping or a list of mappings "
                                                 "after the merge key '<<'")
                for item in self.items(src, path):
                    out.setdefault(item[0], item)
        return list(out.values())

    def scalar(self, node: _Node, path: str):
        if node.kind != "scalar":  # a collection used as a key (guarded in the composer)
            raise self.err(node.line, path, "a mapping key must be a plain value")
        text, tag = node.value, node.tag
        if tag == "!" or (tag is None and not node.plain) or tag == _TAG + "str":
            return text
        if tag is None:
            return self._resolve_plain(node, path)
        kind = tag[len(_TAG):]
        val = self._resolve_plain(node, path)
        if kind == "float" and isinstance(val, (int, float)) and not isinstance(val, bool):
            return float(val)
        want = {"int": int, "bool": bool, "null": type(None), "float": float}[kind]
        if type(val) is not want:
            raise self.err(node.line, path, f"expected a YAML {kind} for tag !!{kind}, "
                                             f"got {text!r}")
        return val

    def _resolve_plain(self, node: _Node, path: str):
        """YAML 1.2 core schema for a plain scalar."""
        text = node.value
        if not text or text[0] not in _NUMERIC_START:
            if _NULL.match(text):
                return None
            return _BOOL.get(text, text)
        m = _INT10.match(text)
        if m:
            return self._int(node, path, m.group(2), 10, m.group(1) == "-")
        m = _INT8.match(text) or _INT16.match(text)
        if m:
            return self._int(node, path, m.group(1), 8 if text[1] == "o" else 16, False)
        if _FLOAT.match(text):
            return float(text)
        m = _INF.match(text)
        if m:
            return float("-inf") if m.group(1) == "-" else float("inf")
        if _NAN.match(text):
            return float("nan")
        return text

    def _int(self, node: _Node, path: str, digits: str, base: int, neg: bool) -> int:
        digits = digits.lstrip("0") or "0"
        # in decimal digits: a hex digit is ~1.2 of them, an octal one ~0.9
        n_dec = len(digits) * {10: 1.0, 8: 0.903, 16: 1.204}[base]
        if n_dec > MAX_INT_DIGITS:
            raise self.err(node.line, path, f"integer too large ({len(digits)} digits; "
                                            f"integers have at most {MAX_INT_DIGITS} digits, "
                                            f"write a float such as 1.0e+30 instead)")
        v = int(digits, base)
        return -v if neg else v
