"""The package's docstrings, written to be read as plain text, rendered as what they mean.

The docstrings are written for ``help()`` and an editor: a list may follow its introducing line
directly and be indented under it, an item's continuation lines are indented (or, wrapped, not),
an indented block after a blank line is a formula or an example, and ``|x|`` is an absolute
value. reStructuredText reads each of those differently (a list in a block quote, a block
quote, a substitution), so each docstring is turned into the reStructuredText it means before
it is rendered, after napoleon has turned its Google-style sections into fields:

- a list starts after a blank line and at the column of the paragraph that introduces it;
- an item's wrapped lines left of its text are aligned with its text, also one that starts
  at the bullet of a list indented under its paragraph (a line at the paragraph's column
  ends the list);
- an indented block after a blank line (outside a field) is a literal block;
- a paragraph's indented continuation line is part of the paragraph;
- ``|x|`` outside inline literals is escaped.
"""

from __future__ import annotations

import re

_LIST_ITEM = re.compile(r"^(\s*)([-*+]|\d+\.) \S")
_BARS = re.compile(r"(?<![\\|`])\|(?=[^\s|`])([^|`]*?[^\s|`\\])\|(?![|_`])")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def _escape_bars(line: str) -> str:
    parts = line.split("``")  # the odd parts are inline literals: left as they are
    return "``".join(p if i % 2 else _BARS.sub(r"\\|\1\\|", p) for i, p in enumerate(parts))


_FIELD = re.compile(r"^\s*:[^:`\s][^:`]*:(\s|$)")  # ":param x: ...", not ":func:`f` is"


def _structural(line: str) -> bool:
    """A field (``:param x:``), a directive, or a line that opens a literal block."""
    s = line.strip()
    return bool(_FIELD.match(line)) or s.startswith("..") or s.endswith("::")


class _Converter:
    def __init__(self):
        self.out: list[str] = []
        self.para_indent = 0  # the column of the paragraph last begun outside a list
        self.para_field = False  # that paragraph is a field or directive: its body left as is
        self.item = None  # in a list: (bullet column, text column) of its last item, as written
        self.shift = 0  # how far the list is moved left, to its paragraph's column
        self.literal = None  # inside a literal block deeper than this column

    def add(self, line: str) -> None:
        out, ind = self.out, _indent(line)
        if not line.strip():
            out.append(line)
            return
        if self.literal is not None:
            if ind > self.literal:
                keep = self.item is not None and line[: self.shift].isspace()
                out.append(line[self.shift :] if keep else line)
                return
            self.literal = None
        prev = out[-1] if out else ""
        prev_blank = not prev.strip()
        bullet = _LIST_ITEM.match(line)
        if self.item is not None and not bullet and self._item_goes_on(line, ind, prev_blank):
            return
        if bullet:
            if self.item is None:  # a list begins: at its paragraph's column, after a blank
                self.shift = 0 if self.para_field else max(0, ind - self.para_indent)
                if not prev_blank and not _structural(prev):
                    out.append("")
            elif ind != self.item[0] and not prev_blank:
                out.append("")  # a nested list (or its end) needs a blank line too
            self.item = (ind, ind + len(bullet.group(2)) + 1)
            line = line[self.shift :] if line[: self.shift].isspace() else line.lstrip()
        elif prev_blank:  # a paragraph begins, or an indented block (a formula, an example)
            if ind > self.para_indent and not self.para_field and out:
                out.extend(["::", "", line])  # shown as written
                self.literal = self.para_indent
                return
            self.para_indent, self.para_field = ind, _structural(line)
        elif not _structural(prev) and ind > _indent(prev):
            line = " " * _indent(prev) + line.lstrip()  # a continuation line, not a block
        if line.rstrip().endswith("::"):
            self.literal = _indent(line)
        out.append(_escape_bars(line))

    def _item_goes_on(self, line: str, ind: int, prev_blank: bool) -> bool:
        """Add ``line`` to the list item before it, if it continues it; else end the list."""
        bullet, text = self.item
        lazy = ind == bullet and self.shift > 0 and not prev_blank  # wrapped to the bullet
        if ind > bullet or lazy:
            if ind >= text:  # under the item's text (a directive's body deeper): as written
                line = line[self.shift :]
            else:  # a wrapped line left of the item's text: aligned with it
                line = " " * (text - self.shift) + line.lstrip()
            if line.rstrip().endswith("::"):
                self.literal = text - self.shift
            self.out.append(_escape_bars(line))
            return True
        if not prev_blank:
            self.out.append("")  # the list ends: a blank line after it
        self.item, self.shift = None, 0
        return False


def plain_text_to_rst(lines: list[str]) -> list[str]:
    converter = _Converter()
    for line in lines:
        converter.add(line)
    return converter.out


def _process_docstring(app, what, name, obj, options, lines):
    lines[:] = plain_text_to_rst(lines)


def setup(app):
    app.connect("autodoc-process-docstring", _process_docstring, priority=600)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
