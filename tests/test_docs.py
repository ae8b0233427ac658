"""The docs stay in step with what they describe."""
import re
from pathlib import Path

RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"


def test_results_index_names_every_entry_and_nothing_else():
    """benchmarks/results/README.md has one row per folder or file beside it, and each row's
    entry exists: a new result is indexed when it lands, a removed one leaves no stale row."""
    index = (RESULTS / "README.md").read_text()
    listed = re.findall(r"^\| `([^`]+?)/?` \|", index, flags=re.MULTILINE)
    present = sorted(p.name for p in RESULTS.iterdir() if p.name != "README.md")
    assert sorted(set(listed)) == sorted(listed), "an entry is indexed twice"
    assert sorted(set(present) - set(listed)) == [], "not in benchmarks/results/README.md"
    assert sorted(set(listed) - set(present)) == [], "indexed but not in benchmarks/results/"
