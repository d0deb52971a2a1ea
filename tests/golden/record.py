"""Record the golden set: ``python -m tests.golden.record [NAME ...]`` (see cases.py)."""

from __future__ import annotations

import json
import sys

from tests.golden.cases import DATA, cases


def main(names: list[str]) -> int:
    """Record every case, or only those named (e.g. the new ones)."""
    DATA.mkdir(parents=True, exist_ok=True)
    for case in cases():
        if names and case.name not in names:
            continue
        case.path.write_text(json.dumps(case.run(), indent=1, sort_keys=True) + "\n")
        print(f"recorded {case.path.name}: {case.module} {' '.join(case.argv)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
