"""Sphinx configuration of the jaxattn documentation (``make docs``).

The pages are MyST Markdown; the notebook is rendered by myst-nb with its stored outputs (it is
never executed here); the command-line page is generated from ``jaxattn.app.cli._parser()`` and the
API reference from the docstrings, so neither can drift from the code. The three extensions of
this folder show the parser's text as typed (cli_page), render the docstrings' plain-text layout
(plain_docstrings) and serve MathJax from the site itself (offline_math).
"""

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))  # a checkout documents itself, installed or not
sys.path.insert(0, str(HERE))  # and its own extensions, the docs/*.py beside this file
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
    "sphinx_copybutton",  # a copy button on every code block, copying its text as shown
    "cli_page",  # ... with every option, help text and example as typed (docs/cli_page.py)
    "plain_docstrings",  # the docstrings' plain-text lists and blocks (docs/plain_docstrings.py)
    "offline_math",  # MathJax from the site itself; titles' maths as text (docs/offline_math.py)
]

# Text is shown as typed: no curly quotes, no en dash for "--" (an option is `--set`, a value
# 'learner.alpha=0.08;0.04' with its straight quotes).
smartquotes = False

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
napoleon_use_ivar = True  # a dataclass's "Attributes:" as fields, not a second attribute entry

html_theme = "sphinx_book_theme"
html_title = "jaxattn"
html_theme_options = {
    "show_toc_level": 2,
    "navigation_with_keys": False,
}
# The light/dark mode a first visit starts in (left empty, the theme logs a console error).
html_context = {"default_mode": "auto"}
# Code blocks wrap at the page's width instead of being cut (docs/_static/wrap.css).
html_static_path = ["_static"]
html_css_files = ["wrap.css"]
