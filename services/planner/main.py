"""``abcrl-planner --connect ENDPOINT [--name NAME]``: one planner process."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from abcrl.services.common import run_worker


def main(argv: Sequence[str] | None = None) -> int:
    from abcrl.services.planner.worker import Planner

    return run_worker("planner", argv, Planner)


if __name__ == "__main__":
    sys.exit(main())
