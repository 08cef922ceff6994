"""YAML documents that remember where each value came from, for error messages a technician can act on.

Values are built only by PyYAML's safe constructor; the composed node tree is kept beside them so that a
validator can say ``paper.yaml:12: mountings[1].steps[0].spin.rate: expected ...``.
"""

from __future__ import annotations

from typing import Any, Sequence

import yaml

Path = Sequence[str | int]


def format_path(path: Path) -> str:
    """``("mountings", 1, "steps")`` -> ``"mountings[1].steps"``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


class YamlDocument:
    """A YAML text loaded safely, with the line of every node.

    Raises ``error_cls(message)`` for a syntax error (with line and column) or a duplicate mapping key
    (PyYAML would silently keep the last one, hiding a technician's typo).
    """

    def __init__(self, text: str, filename: str, error_cls: type[Exception] = ValueError):
        self.filename = filename
        self.error_cls = error_cls
        loader = yaml.SafeLoader(text)
        try:
            self.root = loader.get_single_node()
            self.data: Any = loader.construct_document(self.root) if self.root is not None else None
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            where = f"{filename}:{mark.line + 1}:{mark.column + 1}" if mark else filename
            raise error_cls(f"{where}: not valid YAML: {exc.problem or exc.context}") from None
        except yaml.YAMLError as exc:
            raise error_cls(f"{filename}: not valid YAML: {exc}") from None
        finally:
            loader.dispose()
        if self.root is not None:
            self._check_duplicates(self.root, ())

    def _check_duplicates(self, node: yaml.Node, path: tuple) -> None:
        if isinstance(node, yaml.MappingNode):
            seen: set = set()
            for key_node, value_node in node.value:
                key = key_node.value
                if key in seen:
                    where = format_path(path + (key,))
                    raise self.error_cls(
                        f"{self.filename}:{key_node.start_mark.line + 1}: {where}: duplicate key {key!r}; "
                        "expected each key once"
                    )
                seen.add(key)
                self._check_duplicates(value_node, path + (key,))
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                self._check_duplicates(item, path + (i,))

    def node(self, path: Path) -> yaml.Node | None:
        """The deepest node along ``path`` that exists (the root for an empty path)."""
        node = self.root
        for part in path:
            child = None
            if isinstance(node, yaml.MappingNode) and not isinstance(part, int):
                child = next((v for k, v in node.value if k.value == part), None)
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
