"""``abcrl-sampler --connect ENDPOINT [--name NAME]``: one sampler process (one per core)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from abcrl.services.common import run_worker


def main(argv: Sequence[str] | None = None) -> int:
    from abcrl.services.sampler.worker import Sampler

    return run_worker("sampler", argv, Sampler)


if __name__ == "__main__":
    sys.exit(main())
