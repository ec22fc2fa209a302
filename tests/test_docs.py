"""The README's claims table says what the committed report computed: its verdicts are the
report's, claim by claim (none is typed in apart from it)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _report_verdicts() -> dict[int, str]:
    text = (ROOT / "docs" / "results" / "REPORT.md").read_text()
    table = text[text.index("| claim | verdict |") :].split("\n\n")[0]
    rows = [line.split("|")[1:3] for line in table.splitlines()[2:]]
    return {int(n): v.strip() for n, v in rows}


def _readme_verdicts() -> dict[int, str]:
    text = (ROOT / "README.md").read_text()
    return {int(n): v for n, v in re.findall(r"^\| (\d)\. [^|]*\| \*\*([a-z ]+)\*\*", text, re.M)}


def test_the_readme_shows_the_reports_verdict_for_every_claim():
    report = _report_verdicts()
    assert set(report) == {1, 2, 3, 4, 5}
    assert _readme_verdicts() == report
