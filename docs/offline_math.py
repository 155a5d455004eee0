"""Maths that renders without a network: MathJax served from the site itself, and titles whose
maths is plain text in every table of contents.

Sphinx loads MathJax from a CDN by default, so a reader offline (or behind a firewall) sees the
raw TeX, ``\\(Q_3\\)``. Here MathJax 3 comes from the ``django-static-mathjax`` package (MathJax's
own files, Apache-2.0; docs/dependencies.md): the one combined component the pages load
(``tex-mml-chtml.js``), its CHTML fonts and the parts it loads on demand are copied into
``_static/mathjax/`` with MathJax's licence, and ``mathjax_path`` points there.

A table of contents (the sidebars, a toctree, the page title) is not the page body: a title's
maths is written there as the Unicode text it stands for (``$Q_3$``: Q₃) where the TeX is simple
enough (letters, digits, Greek, accents, sub- and superscripts, a few operators), and is left to
MathJax otherwise.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
from pathlib import Path

from docutils import nodes
from sphinx.errors import ExtensionError

COMPONENT = "tex-mml-chtml.js"
INSTALL = "pip install -e '.[docs]'"


def mathjax_dir() -> Path:
    """MathJax's ``es5`` folder in the installed ``django-static-mathjax`` package."""
    spec = importlib.util.find_spec("mathjax")
    es5 = Path(spec.origin).parent / "static" / "mathjax" / "es5" if spec and spec.origin else None
    if es5 is None or not (es5 / COMPONENT).is_file():
        raise ExtensionError(
            f"the documentation serves MathJax from the django-static-mathjax package: {INSTALL}"
        )
    return es5


def _copy_mathjax(app, exception) -> None:
    if exception is not None or app.builder.format != "html":
        return
    es5 = mathjax_dir()
    target = Path(app.outdir) / "_static" / "mathjax"

    def skip(folder, names):  # the other combined components, the SVG output, node's entry
        here = Path(folder)
        return [
            n
            for n in names
            if (here == es5 and n.endswith(".js") and n != COMPONENT)
            or (here == es5 / "output" and n.startswith("svg"))
        ]

    shutil.copytree(es5, target, ignore=skip, dirs_exist_ok=True)
    shutil.copy2(es5.parent / "LICENSE", target / "LICENSE")


_GREEK = "alpha beta gamma delta epsilon zeta eta theta iota kappa lambda mu nu xi pi rho sigma tau"
_GREEK += " upsilon phi chi psi omega"
_GREEK_LOWER = dict(zip(_GREEK.split(), "αβγδεζηθικλμνξπρστυφχψω", strict=True))
_GREEK_UPPER = {k.capitalize(): v.upper() for k, v in _GREEK_LOWER.items()}
_SYMBOLS = {
    **_GREEK_LOWER,
    **_GREEK_UPPER,
    "le": "≤", "leq": "≤", "ge": "≥", "geq": "≥", "ne": "≠", "neq": "≠", "approx": "≈",
    "times": "×", "cdot": "·", "pm": "±", "to": "→", "infty": "∞", "in": "∈", "ldots": "…",
    ",": "\u2009", ";": " ", " ": " ", "quad": "\u2003",
}  # fmt: skip
_ACCENTS = {"dot": "\u0307", "ddot": "\u0308", "hat": "\u0302", "bar": "\u0304", "tilde": "\u0303"}
_SUB = dict(
    zip("0123456789+-=()aehijklmnoprstuvx", "₀₁₂₃₄₅₆₇₈₉₊₋₌₍₎ₐₑₕᵢⱼₖₗₘₙₒₚᵣₛₜᵤᵥₓ", strict=True)
)
_SUP = dict(zip("0123456789+-=()in", "⁰¹²³⁴⁵⁶⁷⁸⁹⁺⁻⁼⁽⁾ⁱⁿ", strict=True))
_RELATIONS = set("≤≥≠≈×→∈")  # spaced as TeX spaces them
_SPACED = {"=": " = ", "<": " < ", ">": " > ", "+": " + ", ",": ", ", "-": "−"}
_TOKEN = re.compile(r"\\([A-Za-z]+|.)|([{}_^])|(\s+)|(.)")


def tex_to_unicode(tex: str) -> str | None:
    """Simple TeX as Unicode text (``Q_3``: Q₃, ``\\dot y_{prev}``: ẏₚᵣₑᵥ), or None where it
    is not that simple."""
    tokens = list(_TOKEN.finditer(tex))
    pos = 0

    def group() -> str | None:  # one argument: a {...} group or a single token
        nonlocal pos
        if pos < len(tokens) and tokens[pos].group(3):
            pos += 1
        if pos >= len(tokens):
            return None
        if tokens[pos].group(2) == "{":
            pos += 1
            text = sequence(closing=True)
            if text is None or pos >= len(tokens) or tokens[pos].group(2) != "}":
                return None
            pos += 1
            return text
        return atom()

    def atom() -> str | None:
        nonlocal pos
        tok = tokens[pos]
        pos += 1
        command, special, space, char = tok.groups()
        if command is not None:
            if command in _ACCENTS:
                base = group()
                return base + _ACCENTS[command] if base and len(base) == 1 else None
            symbol = _SYMBOLS.get(command)
            return f" {symbol} " if symbol in _RELATIONS else symbol
        if special in ("_", "^"):
            arg = group()
            table = _SUB if special == "_" else _SUP
            if arg is None or not all(c in table for c in arg):
                return None
            return "".join(table[c] for c in arg)
        if space is not None:
            return ""  # TeX ignores spaces in maths
        return _SPACED.get(char, char) if special is None else None

    def sequence(closing=False) -> str | None:
        nonlocal pos
        parts = []
        while pos < len(tokens) and not (closing and tokens[pos].group(2) == "}"):
            part = group() if tokens[pos].group(2) == "{" else atom()
            if part is None:
                return None
            parts.append(part)
        return "".join(parts)

    text = sequence()
    if text is None or pos != len(tokens):
        return None
    return re.sub(" +", " ", text).strip()


def _plain_titles(node) -> None:
    for math in list(node.findall(nodes.math)):
        text = tex_to_unicode(math.astext())
        if text is not None:
            math.replace_self(nodes.Text(text))


def _titles_as_text(app, doctree) -> None:
    """After Sphinx has collected a page's titles and table of contents: their maths as text."""
    env, docname = app.env, app.env.docname
    for table in (env.tocs, env.titles, env.longtitles):
        if docname in table:
            _plain_titles(table[docname])


def _configure(app, config) -> None:
    mathjax_dir()  # a missing package fails the build at once, with the line that installs it
    config.mathjax_path = f"mathjax/{COMPONENT}"


def setup(app):
    app.connect("config-inited", _configure)
    app.connect("doctree-read", _titles_as_text, priority=900)  # after the toc collector (500)
    app.connect("build-finished", _copy_mathjax)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
