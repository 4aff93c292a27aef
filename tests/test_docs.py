"""README.md and docs/*.md: links resolve, the README stays short, and every figure they quote is
in a file its text links: a results file (experiments/results/...) for what was measured, a source
file for a parameter or an asserted bound.

A figure is a decimal number (8.50, 0.79, -0.06) outside inline code. Integers (seeds, steps,
ports, line counts) and versions (0.10.2, Python ≥ 3.11) are not figures. Each figure must be
backed by a file linked from the unit it sits in (a paragraph, list item or table row); a table
row also counts the links of its table's header rows and of the paragraph directly introducing
the table (a table cites its source once, above its rows). A figure in a unit that links no
backing file is reported too. Backing files:
- results files under experiments/results/: a .md/.csv/.txt file must hold the figure as written;
  a .json/.jsonl file must hold a number that rounds to it at its decimals (JSON keeps full
  precision). A link to a results folder cites every text file under it.
- source files of the repository (gesture_jax/config.py, tests/test_retarget.py, pyproject.toml):
  any text file outside experiments/results/ but markdown (a page that copies a number is no home
  for it), which must hold the figure as a number token (0.85 in ``ratio=0.85``)."""

import json
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results"
README_MAX_LINES = 220
TEXT_SUFFIXES = {".md", ".csv", ".txt", ".json", ".jsonl"}

_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_CODE_SPAN = re.compile(r"`[^`]*`")
# a decimal not part of a version (0.10.2), a word (c0.5x) or a float in e-notation (1.3e-5), with
# its spread when it has one (8.50 ± 0.45: the pair must be in the file as a pair)
_NUMBER = r"(?<![\w.])-?\d+\.\d+(?![\w.]*\d)(?![eE][-+]?\d)"
_FIGURE = re.compile(rf"{_NUMBER}(?: ± {_NUMBER})?")
# "Python ≥ 3.11", "on Python 3.11": a version, not a figure
_PYTHON_VERSION = re.compile(r"\bPython (?:[≥≤<>]=?|[=~!]=)?\s*\d+\.\d+")
_JSON_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _docs() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _units(text: str) -> list[str]:
    """Paragraphs, list items and table rows (indented ones too), fenced code blocks left out."""
    return [unit for unit in _blocks(text) if unit is not None]


def _blocks(text: str) -> list[str | None]:
    """The units of `text` in order, with None where a fenced code block sits."""
    units, current, fenced = [], [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            if current:
                units.append(" ".join(current))
            current, fenced = [], not fenced
            if fenced:
                units.append(None)
            continue
        if fenced:
            continue
        row = line.lstrip().startswith("|")
        starts_unit = row or re.match(r"\s*(?:[-*]|\d+\.)\s", line) is not None
        if not line.strip() or starts_unit or (current and current[-1].lstrip().startswith("|")):
            if current:
                units.append(" ".join(current))
            current = [line] if line.strip() else []
        else:
            current.append(line)
    if current:
        units.append(" ".join(current))
    return units


def _citing(text: str) -> list[tuple[str, str]]:
    """Each unit with the text whose links back its figures: the unit, and for a table row also
    the table's header rows (up to its |---| row) and the paragraph directly above the table."""
    out, context, in_header, previous = [], "", False, None
    for unit in _blocks(text):
        if unit is None:
            previous = None
            continue
        if unit.lstrip().startswith("|"):
            if previous is None or not previous.lstrip().startswith("|"):
                intro = previous if previous and not previous.startswith("#") else ""
                context, in_header = intro, True
            if in_header:
                context += " " + unit
                in_header = re.fullmatch(r"\|[\s:|-]+\|", unit.strip()) is None
            out.append((unit, f"{context} {unit}"))
        else:
            out.append((unit, unit))
        previous = unit
    return out


def _targets(doc: Path, unit: str) -> dict[str, Path]:
    """The relative link targets of a unit, as written and resolved (not web links, anchors)."""
    return {
        target: (doc.parent / target.split("#")[0]).resolve()
        for target in _LINK.findall(unit)
        if not (re.match(r"[a-z]+:", target) or target.startswith("#"))
    }


def _figures(unit: str) -> list[str]:
    prose = _CODE_SPAN.sub(" ", _LINK.sub(lambda m: " " + m.group(0).split("](")[0], unit))
    prose = _PYTHON_VERSION.sub(" ", prose)
    return _FIGURE.findall(prose.replace("\u2212", "-"))


def _result_files(target: Path) -> list[Path]:
    if target.is_dir():
        return sorted(p for p in target.rglob("*") if p.suffix in TEXT_SUFFIXES)
    return [target] if target.suffix in TEXT_SUFFIXES else []


def _source_file(target: Path) -> bool:
    """A text file of the repository outside the results and not a markdown page."""
    inside = RESULTS.parent.parent in target.parents and RESULTS not in target.parents
    if not (inside and target.is_file()) or target.suffix == ".md":
        return False
    try:
        target.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _holds(path: Path, figure: str) -> bool:
    text = path.read_text(encoding="utf-8").replace("\u2212", "-")
    if path.suffix not in {".json", ".jsonl"} or RESULTS not in path.parents:
        return re.search(rf"(?<![\w.]){re.escape(figure)}(?![\w]|\.\d)", text) is not None
    return all(_json_holds(text, part) for part in figure.split(" ± "))


def _json_holds(text: str, figure: str) -> bool:
    decimals = len(figure.split(".")[1])
    value = float(figure)
    for token in _JSON_NUMBER.findall(text):
        number = float(token)
        # the figure is the number rounded to its decimals (half a unit of the last digit, and a
        # float's rounding of that boundary)
        if math.isfinite(number) and abs(number - value) <= 0.5 * 10**-decimals * (1 + 1e-9):
            return True
    return False


def unbacked_figures(doc: Path) -> list[str]:
    """Each figure of `doc` that no file linked from its unit (or its table's header and
    introducing paragraph) holds, including figures whose unit links no results or source file."""
    problems = []
    for unit, citing in _citing(doc.read_text(encoding="utf-8")):
        figures = _figures(unit)
        if not figures:
            continue
        targets = [t for t in _targets(doc, citing).values() if t.exists()]
        files = [
            f for t in targets if RESULTS in t.parents or t == RESULTS for f in _result_files(t)
        ]
        files += [t for t in targets if _source_file(t)]
        names = ", ".join(sorted({_name(f) for f in files})) or "no results or source file"
        for figure in figures:
            if not any(_holds(f, figure) for f in files):
                problems.append(f"{doc.name}: {figure} is in none of {names}: {unit[:100]}")
    return problems


def _name(path: Path) -> str:
    return str(path.relative_to(RESULTS.parent.parent))


def anchors(path: Path) -> set[str]:
    """The anchors of a markdown file: GitHub's heading slugs and explicit ``<a id>``s."""
    text = re.sub(r"```.*?```", "", path.read_text(encoding="utf-8"), flags=re.S)
    slugs = {
        re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        for heading in re.findall(r"^#+ (.+)$", text, flags=re.M)
    }
    return slugs | set(re.findall(r'<a id="([^"]+)"', text))


def broken_links(doc: Path) -> list[str]:
    """Relative links of `doc` to a missing file, or to a missing heading of a markdown file."""
    text = re.sub(r"```.*?```", "", doc.read_text(encoding="utf-8"), flags=re.S)
    out = []
    for unit in _units(text):
        for written, target in _targets(doc, unit).items():
            anchor = written.partition("#")[2]
            if not target.exists():
                out.append(f"{doc.name}: {written}")
            elif anchor and target.suffix == ".md" and anchor not in anchors(target):
                out.append(f"{doc.name}: {written} (no such heading)")
    return out


@pytest.mark.parametrize("doc", _docs(), ids=lambda p: p.name)
def test_links_resolve(doc):
    assert broken_links(doc) == []


@pytest.mark.parametrize("doc", _docs(), ids=lambda p: p.name)
def test_figures_are_in_the_results_they_cite(doc):
    assert unbacked_figures(doc) == []


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines (at most {README_MAX_LINES})"


def test_the_check_fails_on_an_altered_figure(tmp_path, monkeypatch):
    """The figure check itself: a figure in the cited file passes, the same one altered fails, a
    JSON figure passes at its rounding and fails beyond it, a version number is no figure, an
    unlinked figure fails, a table row inherits its introducing paragraph's link, and a source
    file backs a parameter it holds."""
    results = tmp_path / "experiments" / "results"
    results.mkdir(parents=True)
    (results / "t.md").write_text("| MFCC | 8.50 ± 0.45 | -0.06 |\n", encoding="utf-8")
    (results / "t.json").write_text(json.dumps({"ratio": 0.7891, "n": 3}), encoding="utf-8")
    monkeypatch.setattr(f"{__name__}.RESULTS", results)
    doc = tmp_path / "README.md"

    def check(text: str) -> list[str]:
        doc.write_text(text, encoding="utf-8")
        return unbacked_figures(doc)

    cite = "[t](experiments/results/t.md)"
    assert check(f"APE 8.50 ± 0.45, R² −0.06 with jax 0.10.2 ({cite}).\n") == []
    assert len(check(f"APE 8.51 ± 0.45 ({cite}).\n")) == 1
    assert len(check(f"APE 8.50 ± 0.06 ({cite}).\n")) == 1  # both figures are in the file
    assert len(check(f"| proposed | 8.50 | 9.99 `1.25` | {cite} |\n")) == 1
    assert check(f"APE `--x=8.51`, on Python ≥ 3.11.\n\n{cite} 8.50\n") == []
    assert check(f"APE 8.50, unlinked.\n\n{cite} 8.50\n") == [
        "README.md: 8.50 is in none of no results or source file: APE 8.50, unlinked."
    ]
    table = "| model | APE |\n|---|---|\n| proposed | 8.50 ± 0.45 |\n"
    assert check(f"The runs ({cite}):\n\n{table}") == []  # rows inherit the intro's link
    assert len(check(f"The runs ({cite}):\n\n{table}| other | 8.51 |\n")) == 1
    assert len(check(f"The runs ({cite}):\n\n```\nx\n```\n\n{table}")) == 1  # not directly
    assert len(check(f"The runs ({cite}).\n\nOther text.\n\n{table}")) == 1
    (tmp_path / "config.py").write_text("RATIO = 0.85  # lower / upper\n", encoding="utf-8")
    source = "[config.py](config.py)"
    assert check(f"The lower bone is 0.85× the upper ({source}).\n") == []
    assert len(check(f"The lower bone is 0.8× the upper ({source}).\n")) == 1
    (tmp_path / "page.md").write_text("The lower bone is 0.85× the upper.\n", encoding="utf-8")
    assert len(check("The lower bone is 0.85× the upper ([t](page.md)).\n")) == 1  # a page
    json_cite = "[t](experiments/results/t.json)"
    assert check(f"0.79 × ({json_cite})\n") == []
    assert len(check(f"0.80 × ({json_cite})\n")) == 1
    check("- 8.50 ([gone](experiments/results/missing.md), [t](experiments/results/t.md))\n")
    assert broken_links(doc) == ["README.md: experiments/results/missing.md"]
    (tmp_path / "page.md").write_text("# Close codes, `1008`\n", encoding="utf-8")
    doc.write_text("[a](page.md#close-codes-1008) [b](page.md#close)\n", encoding="utf-8")
    assert broken_links(doc) == ["README.md: page.md#close (no such heading)"]
