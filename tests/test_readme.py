"""The README's learning and performance tables quote committed results: every table row of its
Learning results and Performance sections draws on a file under benchmarks/results/ that the row,
or the last paragraph before its table, links, and every decimal figure of the row appears in one
of those files. Regenerating a table without updating the README fails here. (Figures in the
prose between the tables are not checked.)"""

import os
import re

from helpers import ROOT


def section(text: str, title: str) -> str:
    start = text.index(f"\n## {title}")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


LINK = r"\]\((benchmarks/results/[^)#]+)\)"


def rows_with_sources(text: str) -> list[tuple[str, list[str]]]:
    """(row, the results files it draws on) for every Markdown table row: the files the row links,
    or, for a row that links none, those that the last paragraph before its table links."""
    found, current, last, lines = [], [], [], text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("|"):
            if not (line.startswith("|-") or (i + 1 < len(lines) and lines[i + 1].startswith("|-"))):  # no header
                above = current or last
                found.append((line, re.findall(LINK, line) or [link for text in above for link in re.findall(LINK, text)]))
        elif not line.strip():
            last, current = (current or last), []
        else:
            current.append(line)
    return found


def test_every_decimal_in_a_sourced_table_row_is_in_its_source():
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    rows = [row for title in ("Learning results", "Performance") for row in rows_with_sources(section(readme, title))]
    assert len(rows) >= 30
    unsourced = [row[:80] for row, links in rows if not links]
    assert not unsourced, "table rows with no results file linked:\n" + "\n".join(unsourced)
    missing = []
    for row, links in rows:
        sources = ""
        for link in links:
            with open(os.path.join(ROOT, link)) as f:
                sources += f.read()
        cells = row.split("|")[2:]  # the first cell names the preset or case, whose digits are no figures
        for figure in re.findall(r"(?<![\w.])-?\d+\.\d+(?![\w.])", "|".join(cells)):
            if figure not in sources:
                missing.append(f"{figure} in: {row[:80]}")
    assert not missing, "\n".join(missing)
