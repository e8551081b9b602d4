"""The one way hierloc reads YAML it did not write (profiles, device files, calibrations):
``yaml.SafeLoader`` without anchors and aliases (an alias bomb expands a few KB into GB), at most
``MAX_DEPTH`` levels deep (PyYAML recurses per level), and brackets counted before parsing
(PyYAML's scanner is quadratic in flow nesting). Errors are one line: the problem and where,
never the file's text (PyYAML's messages quote it).
"""

from __future__ import annotations

import yaml

MAX_DEPTH = 32


class YamlRefused(ValueError):
    """Text that is not YAML hierloc reads; the message says why and where (no file name: the caller adds it)."""


class _Loader(yaml.SafeLoader):
    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent) or getattr(self.peek_event(), "anchor", None):
            mark = self.peek_event().start_mark
            raise YamlRefused(f"line {mark.line + 1}: YAML anchors and aliases (&, *) are not allowed")
        self._depth = getattr(self, "_depth", 0) + 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise YamlRefused(f"line {mark.line + 1}: nested deeper than {MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def flow_depth(text: str) -> int:
    """Deepest nesting of [ ] and { } outside quotes and comments (a cheap pre-check)."""
    depth = deepest = 0
    for line in text.splitlines():
        quote = ""
        for char in line:
            if quote:
                quote = "" if char == quote else quote
            elif char in "'\"":
                quote = char
            elif char == "#":
                break
            elif char in "[{":
                depth += 1
                deepest = max(deepest, depth)
            elif char in "]}":
                depth = max(0, depth - 1)
    return deepest


def load_yaml(text: str):
    """The YAML document in ``text`` (None when empty); raises :class:`YamlRefused`."""
    if flow_depth(text) > MAX_DEPTH:
        raise YamlRefused(f"brackets nested deeper than {MAX_DEPTH} levels")
    try:
        return yaml.load(text, Loader=_Loader)  # a SafeLoader subclass: safe
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(error, "problem", None) or type(error).__name__
        raise YamlRefused(f"{where}{str(problem)[:200]}") from None
    except (RecursionError, MemoryError):
        raise YamlRefused("nested too deeply") from None
