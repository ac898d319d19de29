"""Are two runs the same? Compares results.jsonl files record by record, byte for byte
once the measured wall-clock fields are masked (they are the only fields a rerun may
change). Exit code 0 when every pair matches.

    python benchmarks/same_results.py runs/a/results.jsonl runs/b/results.jsonl
"""

from __future__ import annotations

import re
import sys

CLOCK = re.compile(r'"wall_seconds(_this_process)?": [0-9.eE+-]+')


def masked(path: str) -> list[str]:
    with open(path, encoding="utf-8") as handle:
        return [CLOCK.sub('"wall_seconds": null', line.rstrip("\n")) for line in handle]


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    a, b = masked(argv[0]), masked(argv[1])
    differ = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
    same = len(a) == len(b) and not differ
    print(f"{len(a)} and {len(b)} records; {'identical' if same else 'different'} apart from wall-clock fields"
          + (f" (first difference at record {differ[0] + 1})" if differ else ""))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
