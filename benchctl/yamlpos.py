"""YAML documents that remember where each value came from, for error messages a technician can act on.

Values are built only by PyYAML's safe constructor; the composed node tree is kept beside them so that a
validator can say ``paper.yaml:12: mountings[1].steps[0].spin.rate: expected ...``.

The work a document can cause is bounded before anything is built from it: nesting deeper than
``max_depth`` levels, aliases that would expand to more than ``max_nodes`` values (a "billion laughs" bomb
of a few hundred bytes), recursive aliases and files over ``max_bytes`` are refused with the line they start
at. Every other way a file can be malformed (not UTF-8, control characters, a timestamp or integer the
constructor cannot build, a duplicate key) is refused the same way: ``file:line: what was expected``.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path as _FilePath
from typing import Any, Sequence

import yaml
from yaml.composer import ComposerError
from yaml.constructor import ConstructorError
from yaml.events import AliasEvent

Path = Sequence[str | int]

MAX_DEPTH = 64  # nesting levels; the deepest file benchctl reads needs 8
MAX_NODES = 200_000  # values after alias expansion; a 2000-segment run.yaml has about 25 000
MAX_BYTES = 4 << 20  # a procedure or station file is a few kB, a long run.yaml a few MB


def format_path(path: Path) -> str:
    """``("mountings", 1, "steps")`` -> ``"mountings[1].steps"``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _line_col(text: str, position: int) -> tuple[int, int]:
    """1-based line and column of character ``position`` of ``text``."""
    before = text[:position]
    line = before.count("\n") + 1
    return line, position - (before.rfind("\n") + 1) + 1


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader with the composer's work bounded (depth, alias expansion, recursion) and every
    constructor failure (ValueError from a bad timestamp, an integer over Python's digit limit, ...) turned
    into a marked YAML error at the node that caused it."""

    def __init__(self, stream: str, max_depth: int, max_nodes: int):
        super().__init__(stream)
        self._max_depth = max_depth
        self._max_nodes = max_nodes
        self._depth = 0
        self._sizes: dict[int, int] = {}  # id(node) -> values under it once aliases are expanded (composed)

    def compose_node(self, parent, index):
        if self.check_event(AliasEvent):
            event = self.peek_event()
            node = self.anchors.get(event.anchor)
            if node is not None and id(node) not in self._sizes:  # still being composed: an ancestor
                raise ComposerError(None, None, f"recursive alias *{event.anchor} (it refers to a value that "
                                                "contains it); expected a finite document", event.start_mark)
            return super().compose_node(parent, index)
        event = self.peek_event()
        self._depth += 1
        if self._depth > self._max_depth:
            raise ComposerError(None, None, f"nested deeper than {self._max_depth} levels; expected a flatter "
                                            "document", event.start_mark)
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        size = 1  # this value and, through aliases too, everything under it
        if isinstance(node, yaml.MappingNode):
            size += sum(self._sizes[id(k)] + self._sizes[id(v)] for k, v in node.value)
        elif isinstance(node, yaml.SequenceNode):
            size += sum(self._sizes[id(v)] for v in node.value)
        if size > self._max_nodes:
            raise ComposerError(None, None, f"aliases expand to more than {self._max_nodes} values (an alias "
                                            "bomb?); expected a document of ordinary size", node.start_mark)
        self._sizes[id(node)] = size
        return node

    def fetch_flow_collection_start(self, TokenClass):
        # The scanner looks ahead across an open flow collection ([ or {) at a cost that grows with its depth:
        # stop before the composer would.
        if self.flow_level >= self._max_depth:
            raise ComposerError(None, None, f"nested deeper than {self._max_depth} levels; expected a flatter "
                                            "document", self.get_mark())
        super().fetch_flow_collection_start(TokenClass)

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep)
        except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:
            raise ConstructorError(None, None, f"cannot read this value ({exc})", node.start_mark) from None


class YamlDocument:
    """A YAML text loaded safely, with the line of every node.

    Raises ``error_cls(message)`` for a syntax error (with line and column), a document beyond the bounds
    (module docstring) or a duplicate mapping key (PyYAML would silently keep the last one, hiding a
    technician's typo).
    """

    def __init__(self, text: str, filename: str, error_cls: type[Exception] = ValueError, *,
                 max_depth: int = MAX_DEPTH, max_nodes: int = MAX_NODES):
        self.filename = filename
        self.error_cls = error_cls
        loader = None
        try:
            loader = _BoundedLoader(text, max_depth, max_nodes)
            self.root = loader.get_single_node()
            if self.root is not None:
                self._check_duplicates(self.root)
            self.data: Any = loader.construct_document(self.root) if self.root is not None else None
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            where = f"{filename}:{mark.line + 1}:{mark.column + 1}" if mark else filename
            raise error_cls(f"{where}: not valid YAML: {exc.problem or exc.context}") from None
        except yaml.reader.ReaderError as exc:
            line, col = _line_col(text, exc.position)
            raise error_cls(f"{filename}:{line}:{col}: not valid YAML: character #x{exc.character:04x} is not "
                            "allowed; expected printable text") from None
        except yaml.YAMLError as exc:
            raise error_cls(f"{filename}: not valid YAML: {exc}") from None
        except RecursionError:  # a bound above should have stopped it first; never a traceback
            raise error_cls(f"{filename}: not valid YAML: nested too deeply") from None
        finally:
            if loader is not None:
                loader.dispose()

    @classmethod
    def from_file(cls, path: str | os.PathLike, error_cls: type[Exception] = ValueError, *, what: str = "file",
                  max_bytes: int = MAX_BYTES, **bounds) -> "YamlDocument":
        """Read ``path`` (a regular file of at most ``max_bytes``, UTF-8) and load it; ``self.raw`` keeps the
        bytes (for a checksum). Every failure is ``error_cls`` naming the file (and the line when there is one)."""
        raw = read_bounded(path, error_cls, what=what, max_bytes=max_bytes)
        doc = cls(decode_utf8(raw, str(path), error_cls), str(path), error_cls, **bounds)
        doc.raw = raw
        return doc

    def _check_duplicates(self, root: yaml.Node) -> None:
        """Duplicate keys anywhere in the tree, each node visited once (aliases share nodes)."""
        seen_nodes: set[int] = set()
        stack: list[tuple[yaml.Node, tuple]] = [(root, ())]
        while stack:
            node, path = stack.pop()
            if id(node) in seen_nodes:
                continue
            seen_nodes.add(id(node))
            if isinstance(node, yaml.MappingNode):
                seen: set = set()
                for key_node, value_node in node.value:
                    key = (key_node.tag, key_node.value) if isinstance(key_node, yaml.ScalarNode) else id(key_node)
                    if key in seen:
                        where = format_path(path + (key_node.value,))
                        raise self.error_cls(
                            f"{self.filename}:{key_node.start_mark.line + 1}: {where}: duplicate key "
                            f"{key_node.value!r}; expected each key once")
                    seen.add(key)
                    stack.append((value_node, path + (str(key_node.value),)))
            elif isinstance(node, yaml.SequenceNode):
                stack.extend((item, path + (i,)) for i, item in enumerate(node.value))

    def node(self, path: Path) -> yaml.Node | None:
        """The deepest node along ``path`` that exists (the root for an empty path)."""
        node = self.root
        for part in path:
            child = None
            if isinstance(node, yaml.MappingNode) and not isinstance(part, int):
                child = next((v for k, v in node.value if isinstance(k, yaml.ScalarNode) and k.value == str(part)),
                             None)
            elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and 0 <= part < len(node.value):
                child = node.value[part]
            if child is None:
                break
            node = child
        return node

    def line(self, path: Path) -> int:
        """1-based line of the value at ``path`` (or of its deepest existing ancestor)."""
        node = self.node(path)
        return node.start_mark.line + 1 if node is not None else 1

    def error(self, path: Path, message: str) -> Exception:
        """``error_cls("file:line: path: message")`` for the value at ``path``."""
        where = format_path(path)
        prefix = f"{self.filename}:{self.line(path)}: "
        return self.error_cls(prefix + (f"{where}: " if where else "") + message)


def read_bounded(path: str | os.PathLike, error_cls: type[Exception], *, what: str = "file",
                 max_bytes: int = MAX_BYTES) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (a device such as /dev/zero or a FIFO would never
    end); ``error_cls`` naming the file otherwise."""
    path = _FilePath(path)
    try:
        with open(path, "rb") as fh:
            mode = os.fstat(fh.fileno()).st_mode
            if not stat.S_ISREG(mode):
                raise error_cls(f"{path}: not a regular file; expected a {what}")
            raw = fh.read(max_bytes + 1)
    except OSError as exc:
        raise error_cls(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    if len(raw) > max_bytes:
        raise error_cls(f"{path}: larger than {max_bytes} bytes; expected a {what} of ordinary size")
    return raw


def decode_utf8(raw: bytes, filename: str, error_cls: type[Exception]) -> str:
    """``raw`` as UTF-8 text (a leading byte-order mark dropped), or ``error_cls`` with the line and column of
    the first byte that is not UTF-8."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        col = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise error_cls(f"{filename}:{line}:{col}: not UTF-8 text (byte 0x{raw[exc.start]:02x}: {exc.reason}); "
                        "expected a text file in UTF-8") from None
    return text[1:] if text.startswith("\ufeff") else text
