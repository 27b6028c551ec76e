"""Keep the "Last JSON line" blocks of docs/RESULTS.md current from the benches' own output.

Runs no bench itself. Every bench ends by printing one JSON line with its name (``"bench"``), its
figures, its targets and ``"met"``; this reads such lines from stdin or from the files given, and
rewrites the block of docs/RESULTS.md between ``<!-- bench:NAME -->`` and ``<!-- /bench -->`` with
the last line of each bench, verbatim. Other lines (tables, logs, ``make``'s) are ignored.

``--check`` writes nothing and fails when a block differs from the line given for it. Either way a
line whose bench has no block is a failure, and so is an input without any bench line. Ends, as the
benches do, with one JSON line: the benches updated (or stale) and ``"met"``.

    make bench | .venv/bin/python bench/results.py
    .venv/bin/python bench/horizon.py > horizon.log; .venv/bin/python bench/results.py --check horizon.log
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "RESULTS.md"
BLOCK = re.compile(r"(<!-- bench:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /bench -->)", re.S)


def bench_lines(lines: list[str]) -> dict[str, str]:
    """The last bench JSON line of each bench in ``lines``, by bench name."""
    found: dict[str, str] = {}
    for line in lines:
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            doc = json.loads(line)
        except ValueError:
            continue
        if isinstance(doc, dict) and isinstance(doc.get("bench"), str) and "met" in doc:
            found[doc["bench"]] = line
    return found


def block(line: str) -> str:
    return f"```json\n{line}\n```\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", type=Path, help="bench outputs (default: stdin)")
    ap.add_argument("--check", action="store_true", help="compare only: fail when a block is stale")
    ap.add_argument("--results", type=Path, default=RESULTS, help="the results page (docs/RESULTS.md)")
    args = ap.parse_args()
    if args.files:
        lines = [ln for f in args.files for ln in f.read_text(encoding="utf-8").splitlines()]
    else:
        lines = [] if sys.stdin.isatty() else sys.stdin.read().splitlines()
    found = bench_lines(lines)
    text = args.results.read_text(encoding="utf-8")
    bodies = {m["name"]: m["body"] for m in BLOCK.finditer(text)}
    unknown = sorted(set(found) - set(bodies))
    changed = sorted(n for n in found if n in bodies and bodies[n] != block(found[n]))

    def rewrite(m: re.Match[str]) -> str:
        name = m["name"]
        return m.group(1) + (block(found[name]) if name in found else m["body"]) + m.group(4)

    if changed and not args.check:
        args.results.write_text(BLOCK.sub(rewrite, text), encoding="utf-8")
    for name in unknown:
        print(f"{args.results}: no block <!-- bench:{name} --> for this bench", file=sys.stderr)
    if not found:
        print("no bench JSON line in the input", file=sys.stderr)
    met = bool(found) and not unknown and not (args.check and changed)
    out = {"stale" if args.check else "updated": changed, "unknown": unknown, "met": met}
    print(json.dumps(out))
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
