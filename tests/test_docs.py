"""The documentation: the Sphinx site builds with warnings as errors, the command-line page holds
every option of the parser, the specification has every section the code cites, the library
guide's one-transition example learns, and every relative link of the Markdown pages resolves."""

import argparse
import re
from pathlib import Path

import numpy as np
import pytest

from jaxattn.app import cli
from jaxattn.benchmarks import run as bench_run

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", ROOT / "BENCHMARKS.md", *sorted(DOCS.rglob("*.md"))]


@pytest.fixture(scope="module")
def html(docs_site) -> Path:
    """The site built as `make docs` builds it (-W: any warning fails), once a session
    (conftest.py; tests/test_site.py opens the same pages in a browser)."""
    return docs_site


def _parsers(parser, prog="jaxattn"):
    """Every (prog, parser) of the command, subcommands included."""
    yield prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{prog} {name}")


def test_the_site_builds_and_shows_every_page(html):
    pages = {p.relative_to(html).as_posix() for p in html.rglob("*.html")}
    for page in (
        "index",
        "getting-started",
        "cli",
        "library",
        "design",
        "spec",
        "benchmarks",
        "dependencies",
        "results/capture",
        "results/depth",
        "results/guiding",
        "results/generalize",
        "notebooks/explore_qtables",
        "api/index",
        "api/train",
    ):
        assert f"{page}.html" in pages, page
    # the figures the results pages show are copied into the site
    images = {p.name for p in (html / "_images").iterdir()}
    assert {"fig3_sigma2_0.0225.png", "depth.png", "fig8.png", "generalize.png"} <= images


def test_the_cli_page_has_every_option_of_the_parsers(html):
    text = (html / "cli.html").read_text()
    options = set()
    parsers = [*_parsers(cli._parser()), ("jaxattn bench", bench_run._parser())]
    for prog, parser in parsers:
        assert prog.split()[-1] in text, prog
        for action in parser._actions:
            options.update(s for s in action.option_strings if s.startswith("--"))
    assert len(options) > 20
    missing = sorted(o for o in options if o not in text)
    assert not missing, missing


def test_the_cli_page_shows_help_as_typed(html):
    """Every help text as `--help` prints it (no smart quotes or dashes), each default once,
    every examples epilog a code block of its lines."""
    import html as entities

    page = entities.unescape((html / "cli.html").read_text())
    text = " ".join(re.sub(r"<[^>]+>", " ", page).split())
    for prog, parser in [*_parsers(cli._parser()), ("jaxattn bench", bench_run._parser())]:
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue  # -h, which the page leaves out
            if action.help and action.help != argparse.SUPPRESS:
                helped = " ".join(formatter._expand_help(action).split())
                assert helped in text, (prog, action.dest, helped)
        if parser.epilog and parser.epilog.startswith("examples:"):
            for line in parser.epilog.splitlines()[1:]:
                assert f"\n{line.strip()}\n" in page or f">{line.strip()}\n" in page, line
    for item in re.findall(r"<dt><kbd>(.*?)</dd>", page, re.S):  # the help's or the page's
        assert item.count("Default:") + ("(default" in item) <= 1, item


def test_the_api_reference_documents_the_trainer(html):
    text = (html / "api" / "train.html").read_text()
    for name in (
        "jaxattn.trainer.train.train",
        "jaxattn.trainer.train.TrainResult",
        "jaxattn.trainer.chunk_xla.XlaChunk",
    ):
        assert f'id="{name}"' in text, name


def test_every_spec_section_the_code_cites_exists():
    spec = (DOCS / "spec.md").read_text()
    headings = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?) ", spec, re.M))
    assert {"1", "2", "2.1", "3"} <= headings
    assert re.search(r"^### Dominance$", spec, re.M)
    cited = set()
    for path in [*ROOT.glob("jaxattn/**/*.py"), *ROOT.glob("experiments/*.py")]:
        cited |= set(re.findall(r"(?:SPEC|docs/spec\.md) §(\d+(?:\.\d+)?)", path.read_text()))
    assert cited, "the code cites the specification by section"
    assert cited <= headings, sorted(cited - headings)


def _links(page: Path):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if not re.match(r"[a-z]+:", target) and not target.startswith("#"):
            yield target.split("#")[0]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page):
    missing = [t for t in _links(page) if not (page.parent / t).exists()]
    assert not missing, missing


def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    # its set-up in a newcomer's order: install, the command from the venv, the first command,
    # the two commands that do everything, the GPU variant
    setup = text.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    blocks = [b.splitlines() for b in re.findall(r"```sh\n(.*?)```", setup, re.S)]
    assert [line.split()[:2] for line in blocks[0]] == [["make", "venv"]]
    assert blocks[1][0] == "source .venv/bin/activate" and ".venv/bin/jaxattn" in setup
    assert blocks[1][1].startswith("jaxattn reproduce capture --sets 10")
    assert [line.split()[:2] for line in blocks[2]] == [["make", x] for x in ("reproduce", "test")]
    assert blocks[3][0] == "make reproduce GPU=cuda12"
    assert "make notebook" in text


def _experiments() -> list[str]:
    (reproduce,) = [p for prog, p in _parsers(cli._parser()) if prog == "jaxattn reproduce"]
    (sub,) = [a for a in reproduce._actions if isinstance(a, argparse._SubParsersAction)]
    return [name for name in sub.choices if name != "all"]


def test_the_front_door_lists_every_experiment():
    """The README's command line and documentation list and the getting-started page name every
    experiment `reproduce all` runs, with its results page."""
    readme = (ROOT / "README.md").read_text()
    guide = (DOCS / "getting-started.md").read_text()
    assert "tuning" in _experiments()
    for name in _experiments():
        assert f"jaxattn reproduce {name} " in readme, name
    for page in sorted((DOCS / "results").glob("*.md")):
        assert f"(docs/results/{page.name})" in readme, page.name
        assert f"(results/{page.name})" in guide, page.name
    assert "jaxattn reproduce tuning" in guide


def _transition_example() -> str:
    guide = (DOCS / "library.md").read_text()
    section = guide.split("## One transition at a time", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_guide_one_transition_example_learns_the_chain():
    ns: dict = {}
    exec(compile(_transition_example(), "docs/library.md", "exec"), ns)
    q, rewards = ns["q"], ns["rewards"]
    # From the middle, the best return after right / stay / left is gamma^2, gamma^3, gamma^4
    # (0.81, 0.729, 0.656: +1 three, four, five steps on); epsilon-greedy values lie below.
    assert float(q[2]) > float(q[1]) > float(q[0])
    assert 0.7 < float(q[2]) <= 0.81 + 1e-6
    # most episodes end at the rewarding end once learned: far more +1 than -1 in the last third
    last = np.asarray(rewards)[-1000:]
    assert (last == 1).sum() > 5 * (last == -1).sum()
