"""Merge the JSON results of parallel benchmark processes into one file (the device returns <= 8).

    python -m benchmarks.merge_results OUT.json part1.json part2.json ...

Each input lands under ``parts[<file stem>]``; a missing or unreadable input is recorded
as an error entry, so a crashed process is visible rather than silently absent.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2:
        raise SystemExit("usage: python -m benchmarks.merge_results OUT.json IN.json [IN.json ...]")
    out, parts = Path(argv[0]), {}
    for name in argv[1:]:
        p = Path(name)
        try:
            parts[p.stem] = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            parts[p.stem] = {"error": f"{type(e).__name__}: {e}"}
    out.write_text(json.dumps({"parts": parts}, indent=1))


if __name__ == "__main__":
    main()
