"""Record the golden set: ``python -m tests.golden.record`` (see ``tests/golden/cases.py``)."""

from __future__ import annotations

import json

from tests.golden.cases import DATA, cases


def main() -> int:
    DATA.mkdir(parents=True, exist_ok=True)
    for case in cases():
        case.path.write_text(json.dumps(case.run(), indent=1, sort_keys=True) + "\n")
        print(f"recorded {case.path.name}: zenrl {' '.join(case.argv)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
