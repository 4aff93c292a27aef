"""README.md and docs/*.md: links resolve, the README stays short, and every figure quoted beside a
link to a results file (experiments/results/...) appears in that file.

A figure is a decimal number (8.50, 0.79, -0.06) outside inline code, in a paragraph, list item or
table row that links a results file: the unit that cites its source. Integers (seeds, steps,
ports, line counts) and versions (0.10.2) are not figures. A .md/.csv/.txt file must hold the
figure as written; a .json file must hold a number that rounds to it at its decimals (JSON keeps
full precision). A link to a results folder cites every text file under it."""

import json
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results"
README_MAX_LINES = 220
TEXT_SUFFIXES = {".md", ".csv", ".txt", ".json"}

_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_CODE_SPAN = re.compile(r"`[^`]*`")
# a decimal not part of a version (0.10.2), a word (c0.5x) or a float in e-notation (1.3e-5), with
# its spread when it has one (8.50 ± 0.45: the pair must be in the file as a pair)
_NUMBER = r"(?<![\w.])-?\d+\.\d+(?![\w.]*\d)(?![eE][-+]?\d)"
_FIGURE = re.compile(rf"{_NUMBER}(?: ± {_NUMBER})?")
_JSON_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _docs() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _units(text: str) -> list[str]:
    """Paragraphs, list items and table rows, fenced code blocks left out."""
    units, current, fenced = [], [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            continue
        starts_unit = line.startswith("|") or re.match(r"\s*(?:[-*]|\d+\.)\s", line) is not None
        if not line.strip() or starts_unit or (current and current[-1].startswith("|")):
            if current:
                units.append(" ".join(current))
            current = [line] if line.strip() else []
        else:
            current.append(line)
    if current:
        units.append(" ".join(current))
    return units


def _targets(doc: Path, unit: str) -> dict[str, Path]:
    """The relative link targets of a unit, as written and resolved (not web links, anchors)."""
    return {
        target: (doc.parent / target.split("#")[0]).resolve()
        for target in _LINK.findall(unit)
        if not (re.match(r"[a-z]+:", target) or target.startswith("#"))
    }


def _figures(unit: str) -> list[str]:
    prose = _CODE_SPAN.sub(" ", _LINK.sub(lambda m: " " + m.group(0).split("](")[0], unit))
    return _FIGURE.findall(prose.replace("\u2212", "-"))


def _result_files(target: Path) -> list[Path]:
    if target.is_dir():
        return sorted(p for p in target.rglob("*") if p.suffix in TEXT_SUFFIXES)
    return [target] if target.suffix in TEXT_SUFFIXES else []


def _holds(path: Path, figure: str) -> bool:
    text = path.read_text(encoding="utf-8").replace("\u2212", "-")
    if path.suffix != ".json":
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
    """Each figure of `doc` quoted beside a results link that none of the linked files holds."""
    problems = []
    for unit in _units(doc.read_text(encoding="utf-8")):
        cited = [t for t in _targets(doc, unit).values() if RESULTS in t.parents or t == RESULTS]
        files = [f for t in cited if t.exists() for f in _result_files(t)]
        if not files:
            continue
        for figure in _figures(unit):
            if not any(_holds(f, figure) for f in files):
                names = ", ".join(str(f.relative_to(RESULTS.parent.parent)) for f in files)
                problems.append(f"{doc.name}: {figure} is in none of {names}: {unit[:100]}")
    return problems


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
    JSON figure passes at its rounding and fails beyond it, and a version number is no figure."""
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
    assert check(f"APE 8.51 `--x=8.51`, unlinked.\n\n{cite} 8.50\n") == []
    json_cite = "[t](experiments/results/t.json)"
    assert check(f"0.79 × ({json_cite})\n") == []
    assert len(check(f"0.80 × ({json_cite})\n")) == 1
    check("- 8.50 ([gone](experiments/results/missing.md), [t](experiments/results/t.md))\n")
    assert broken_links(doc) == ["README.md: experiments/results/missing.md"]
    (tmp_path / "page.md").write_text("# Close codes, `1008`\n", encoding="utf-8")
    doc.write_text("[a](page.md#close-codes-1008) [b](page.md#close)\n", encoding="utf-8")
    assert broken_links(doc) == ["README.md: page.md#close (no such heading)"]
