"""The command-line page as ``jaxattn COMMAND --help`` says it: sphinx-argparse's ``argparse``
directive, with every help text, description and epilog shown as typed.

sphinx-argparse reads each of those strings as reStructuredText, which they are not: ``--set``
would become an en dash (with Sphinx's smart quotes), ``*`` or ``|x|`` markup, and the
``examples:`` epilog (a line, then indented commands) a definition list. Here each string is
first turned into the reStructuredText that shows it verbatim: its paragraphs with every markup
character escaped, and a block indented under a line (an epilog's examples) a literal block, one
command a line. Help texts are expanded as argparse expands them (``%(default)s``), and the
directive's own "Default: ..." is added only to an option whose help does not already state its
default, so that every default is shown once.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import textwrap

from docutils import nodes
from sphinxarg import ext as sphinxarg

_MARKUP = re.compile(r"([^\w\s])")  # every character that could be markup: escaped
_SUPPRESS = "==SUPPRESS=="
_UNINFORMATIVE = {"None", "False", "[]", "()", "''", ""}


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def text_to_rst(text: str) -> str:
    """Plain text (a help string, a description, an epilog) as reStructuredText that renders
    as typed: paragraphs of escaped text, and a run of lines indented deeper than the line
    before it a literal block."""
    lines = textwrap.dedent(text.expandtabs()).strip("\n").splitlines()
    out: list[str] = []
    para: list[str] = []

    def flush() -> None:
        if para:
            out.extend([_MARKUP.sub(r"\\\1", " ".join(s.strip() for s in para)), ""])
            para.clear()

    i = 0
    while i < len(lines):
        line = lines[i]
        if not line.strip():
            flush()
            i += 1
            continue
        if _indent(line) > 0:  # an indented block: shown line for line
            block = []
            while i < len(lines) and (not lines[i].strip() or _indent(lines[i]) > 0):
                block.append(lines[i])
                i += 1
            while block and not block[-1].strip():
                block.pop()
            flush()
            shown = textwrap.dedent("\n".join(block)).split("\n")
            out.extend(["::", "", *("    " + s for s in shown), ""])
            continue
        para.append(line)
        i += 1
    flush()
    return "\n".join(out)


def _expand_helps(parser: argparse.ArgumentParser) -> None:
    """Every help of ``parser`` and its subcommands as argparse prints it (``%(default)s``
    filled in), with ``%`` doubled for sphinx-argparse's own ``%`` formatting."""
    formatter = parser._get_formatter()
    for action in parser._actions:
        if action.help and action.help != argparse.SUPPRESS:
            with contextlib.suppress(Exception):
                action.help = formatter._expand_help(action).replace("%", "%%")
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _expand_helps(sub)


def _verbatim(data: dict) -> dict:
    """A copy of sphinx-argparse's description of a parser with its strings as
    :func:`text_to_rst` makes them, and a default only where the help does not state it."""
    data = dict(data, _verbatim=True)
    for key in ("description", "epilog", "help"):
        if data.get(key):
            data[key] = text_to_rst(data[key])
    groups = []
    for group in data.get("action_groups", ()):
        group = dict(group)
        if group.get("description"):
            group["description"] = text_to_rst(group["description"])
        options = []
        for option in group["options"]:
            option = dict(option)
            helped = "default" in option.get("help", "").lower()
            if helped or str(option.get("default")) in _UNINFORMATIVE:
                option["default"] = _SUPPRESS
            if option.get("help"):
                option["help"] = text_to_rst(option["help"])
            options.append(option)
        group["options"] = options
        groups.append(group)
    if "action_groups" in data:
        data["action_groups"] = groups
    if "children" in data:
        data["children"] = [_verbatim(c) for c in data["children"]]
    return data


class VerbatimArgParse(sphinxarg.ArgParseDirective):
    """sphinx-argparse's directive, every string shown as typed (see the module)."""

    def run(self):
        parse = sphinxarg.parse_parser

        def parse_expanded(parser, *args, **kwargs):
            _expand_helps(parser)
            return parse(parser, *args, **kwargs)

        sphinxarg.parse_parser = parse_expanded  # the module's own name, for this call only
        try:
            items = super().run()
        finally:
            sphinxarg.parse_parser = parse
        for item in items:  # usage lines and examples: plain text, not guessed-at code
            for block in item.findall(nodes.literal_block):
                block["language"] = "text"
        return items

    def _nested_parse_paragraph(self, text):
        return super()._nested_parse_paragraph(text_to_rst(text))

    def _print_action_groups(self, data, *args, **kwargs):
        if not data.get("_verbatim"):
            data = _verbatim(data)
        return super()._print_action_groups(data, *args, **kwargs)

    def _print_subcommands(self, data, *args, **kwargs):
        if not data.get("_verbatim"):
            data = _verbatim(data)
        return super()._print_subcommands(data, *args, **kwargs)


def setup(app):
    app.setup_extension("sphinxarg.ext")
    app.add_directive("argparse", VerbatimArgParse, override=True)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
