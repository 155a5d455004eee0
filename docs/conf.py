"""Sphinx configuration of the jaxattn documentation (``make docs``).

The pages are MyST Markdown; the notebook is rendered by myst-nb with its stored outputs (it is
never executed here); the command-line page is generated from ``jaxattn.app.cli._parser()`` and the
API reference from the docstrings, so neither can drift from the code.
"""

import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # a checkout documents itself, installed or not
# Importing jaxattn.app.cli must not touch a GPU or start threads of XLA's CPU pool.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

project = "jaxattn"
author = "the jaxattn authors"
copyright = "the jaxattn authors"
release = version = __import__("jaxattn").__version__

extensions = [
    "myst_nb",  # MyST Markdown pages and notebooks (it brings myst_parser with it)
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",  # the docstrings' Google-style "Args:" / "Returns:" sections
    "sphinx.ext.viewcode",
    "sphinxarg.ext",  # the CLI page, from the argparse parser itself
]

root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**.ipynb_checkpoints"]
source_suffix = {".md": "myst-nb", ".ipynb": "myst-nb"}

# MyST: $...$ maths, ::: fences, heading anchors for links such as spec.md#21-depth-extension
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3

# The notebook is shown as committed, with its stored outputs: executing it would train.
nb_execution_mode = "off"
# Outputs a static page cannot show (an interactive widget without its saved state) are left out.
suppress_warnings = ["mystnb.unknown_mime_type"]

# Docstrings: the source order of members, type hints in the description, not the signature.
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

html_theme = "sphinx_book_theme"
html_title = "jaxattn"
html_theme_options = {
    "show_toc_level": 2,
    "navigation_with_keys": False,
}
napoleon_use_ivar = True  # a dataclass's "Attributes:" as fields, not a second attribute entry

# The package's docstrings are written to be read as plain text (``help()``, an editor): lists
# follow their introducing line directly, continuation lines are indented, and |x| means an
# absolute value. reStructuredText reads each of those differently (a block quote, a
# substitution), so the docstrings are made into the reStructuredText they mean before they
# are rendered, after napoleon has turned their Google-style sections into fields.
_LIST_ITEM = re.compile(r"^(\s*)([-*+]|\d+\.) \S")
_BARS = re.compile(r"(?<![\\|`])\|(?=[^\s|`])([^|`]*?[^\s|`\\])\|(?![|_`])")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def _escape_bars(line: str) -> str:
    parts = line.split("``")  # the odd parts are inline literals: left as they are
    return "``".join(p if i % 2 else _BARS.sub(r"\\|\1\\|", p) for i, p in enumerate(parts))


def plain_text_to_rst(lines: list[str]) -> list[str]:
    out: list[str] = []
    item_indent = None  # the indentation of the list item being continued, if any
    literal_indent = None  # inside a literal block (after "::") deeper than this
    for line in lines:
        if not line.strip():
            out.append(line)
            continue
        ind = _indent(line)
        if literal_indent is not None:
            if ind > literal_indent:
                out.append(line)
                continue
            literal_indent = None
        prev = out[-1] if out else ""
        prev_blank = not prev.strip()
        item = _LIST_ITEM.match(line)
        structural = prev.lstrip().startswith((":", "..")) or prev.rstrip().endswith("::")
        if item:
            if not prev_blank and item_indent is None and not structural:
                out.append("")  # a list needs a blank line before it
            item_indent = ind
        elif item_indent is not None:
            if ind <= item_indent:
                if not prev_blank:
                    out.append("")  # and one after it
                item_indent = None
        elif not prev_blank and not structural and ind > _indent(prev):
            line = " " * _indent(prev) + line.lstrip()  # a continuation line, not a block
        if line.rstrip().endswith("::"):
            literal_indent = _indent(line)
        out.append(_escape_bars(line))
    return out


def _process_docstring(app, what, name, obj, options, lines):
    lines[:] = plain_text_to_rst(lines)


def setup(app):
    app.connect("autodoc-process-docstring", _process_docstring, priority=600)
