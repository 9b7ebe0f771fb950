"""The README and the pages of docs/ quote committed results. In every section but the README's
two that document the scripts (whose figures are settings, not measurements), every table row
draws on a file under benchmarks/results/ that the row, or the last paragraph before its table,
links (from docs/, as ../benchmarks/results/...); every paragraph
or bullet of prose draws on the files it links and those of the table just above it. Each decimal
figure, and each whole number of seconds, minutes, SPS, milliseconds, microseconds, percent or
times, must stand in one of those files, sign included: regenerating a table without updating the
README fails here, and so does a figure with no committed source. Targets (after <, >, <=, >=)
and tolerances (within N) are no measurements and are left out."""

import glob
import os
import re

from helpers import ROOT

LINK = r"\]\((?:\.\./)?(benchmarks/results/[^)#]+)(?:#[^)]*)?\)"  # a results file, an anchor in it allowed
DECIMAL = r"(?<![\w.])(?<![A-Za-z]-)-?\d+\.\d+(?![\w.])"  # not the 0.05 of a name like end-e-0.05
UNIT = r" ?(?:s\b|SPS|ms|us\b|%|x\b| minutes?\b)"
WITH_UNIT = rf"(?<![\w.,-])(?:\d{{1,3}}(?:,\d{{3}})+|\d+)(?={UNIT})"
VERSION = r"(?:Python|torch|gymnasium|EnvPool|tensorboard) \d+(?:\.\d+)+"  # what it ran on, not what it measured
BOUND = r"(?:[<>]=?|within) ?-?[\d,.]+"  # a target or a tolerance, not a measurement


def measured_sections() -> dict[str, str]:
    """The README's '## ' sections by title, less the scripts' own (DDQN: ..., PPO: ...), and every
    section of each page of docs/, its text before the first '## ' included."""
    with open(os.path.join(ROOT, "README.md")) as f:
        parts = re.split(r"\n## ", f.read())[1:]
    sections = {part.split("\n", 1)[0]: part for part in parts if not part.startswith(("DDQN:", "PPO:"))}
    for path in sorted(glob.glob(os.path.join(ROOT, "docs", "*.md"))):
        with open(path) as f:
            intro, *parts = re.split(r"\n## ", f.read())
        page = os.path.basename(path)
        sections[f"{page}: its introduction"] = intro
        sections.update({f"{page}: {part.split(chr(10), 1)[0]}": part for part in parts})
    return sections


def quoted_parts(text: str) -> list[tuple[str, str, list[str]]]:
    """(kind, text, the results files it draws on) for every table row ('row') and every paragraph
    or bullet ('prose') outside code blocks, headings and images. A bullet also draws on the
    files of the paragraph that introduces its list."""
    parts, lines = [], text.splitlines() + [""]
    paragraph, last_paragraph_links, intro_links, table_links, in_code = [], [], [], [], False

    def close_paragraph():
        nonlocal paragraph, last_paragraph_links, intro_links
        if paragraph:
            block = " ".join(paragraph)
            links = re.findall(LINK, block)
            bullet = block.startswith("- ")
            parts.append(("prose", block, links + table_links + (intro_links if bullet else [])))
            last_paragraph_links = links
            if not bullet:
                intro_links = links
        paragraph = []

    for i, line in enumerate(lines):
        if line.startswith("```"):
            close_paragraph()
            in_code = not in_code
        elif in_code:
            continue
        elif line.startswith("|"):
            if not paragraph and not lines[i - 1].startswith("|"):  # a table begins
                table_links = []
            close_paragraph()
            header = line.startswith("|-") or lines[i + 1].startswith("|-")
            if not header:
                links = re.findall(LINK, line)
                parts.append(("row", line, links or last_paragraph_links))
                table_links += links or last_paragraph_links
        elif line.startswith("#"):
            close_paragraph()
            table_links, intro_links = [], []
        elif not line.strip() or line.startswith("!["):
            close_paragraph()
        else:
            if line.startswith("- "):
                close_paragraph()
            paragraph.append(line)
    return parts


def figures(text: str) -> list[str]:
    text = re.sub(BOUND, "", re.sub(VERSION, "", re.sub(LINK, "", text)))
    return re.findall(DECIMAL, text) + [n.replace(",", "") for n in re.findall(WITH_UNIT, text)]


def quotes(sources: str, figure: str) -> bool:
    """Whether the figure stands in the sources as a number of its own (12.5 is not in 112.5,
    12.54 or -12.5), a whole number with or without thousands separators."""
    sign, number = ("-", figure[1:]) if figure.startswith("-") else ("(?<!-)", figure)
    spellings = {number, f"{int(number):,}"} if number.isdigit() else {number}
    return any(re.search(rf"(?<![\d.]){sign}{re.escape(spelling)}(?![\d])", sources) for spelling in spellings)


def read_all(paths) -> str:
    text = ""
    for path in dict.fromkeys(paths):
        with open(path) as f:
            text += f.read()
    return text


def test_every_measured_figure_is_in_a_file_it_links():
    sections = measured_sections()
    assert {"Learning results", "Performance", "performance.md: Both cores: `--pipeline`", "reproducing.md: its introduction",
            "runs.md: Interrupted runs: checkpoints and `--resume`"} <= set(sections)
    parts = [part for text in sections.values() for part in quoted_parts(text)]
    assert sum(kind == "row" for kind, _, _ in parts) >= 30 and sum(kind == "prose" for kind, _, _ in parts) >= 30
    missing = []
    for kind, text, links in parts:
        sources = read_all(os.path.join(ROOT, link) for link in links)
        quoted = "|".join(text.split("|")[2:]) if kind == "row" else text  # a row's first cell names its case
        missing += [f"{figure} in: {text[:90]}" for figure in figures(quoted) if not quotes(sources, figure)]
    assert not missing, "figures not in the files they link (or with none linked):\n" + "\n".join(missing)


def test_the_studys_reading_quotes_its_table_its_verdicts_and_the_files_it_links():
    """REPRODUCTION.md's prose on the verdicts (what changed, and reading them) quotes the study's
    table.md and table.csv, its own generated verdicts, and the results files it links."""
    folder = os.path.join(ROOT, "benchmarks", "results", "report")
    with open(os.path.join(folder, "REPRODUCTION.md")) as f:
        text = f.read()
    begin, end = "<!-- claims.py: begin -->", "<!-- claims.py: end -->"
    sources = text[text.index(begin):text.index(end)]
    linked = re.findall(r"\]\(([^):#]+\.(?:md|csv))(?:#[^)]*)?\)", text)
    sources += read_all(os.path.join(folder, name) for name in ["table.md", "table.csv", *linked])
    sections = {part.split("\n", 1)[0]: part for part in re.split(r"\n## ", text)[1:]}
    parts = [part for title in ("What changed since the previous study sweep", "Reading them")
             for kind, part, _ in quoted_parts(sections[title]) if kind == "prose"]
    assert len(parts) >= 10
    missing = [f"{figure} in: {part[:90]}" for part in parts for figure in figures(part) if not quotes(sources, figure)]
    assert not missing, "figures of REPRODUCTION.md in none of its sources:\n" + "\n".join(missing)
