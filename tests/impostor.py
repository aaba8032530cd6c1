"""A client with a stolen sampler certificate tries to speak for others.

    python tests/impostor.py CONFIG ENDPOINT JOB_ID OWN_NAME OTHER_NAME SECONDS

For SECONDS it puts bytes on the job's ``done`` and ``policy`` keys and on
OTHER_NAME's results key (the ACL must drop all three), and on its own
results key (allowed: the coordinator sees and refuses them, which shows the
puts do go out). Prints how many rounds it sent.
"""

from __future__ import annotations

import sys
import time

import zenoh

from abcrl.net import keys
from abcrl.net.session import client_config, put


def main() -> None:
    config, endpoint, job, own, other, seconds = sys.argv[1:7]
    conf = client_config([endpoint], config_file=config, lease_ms=None)
    rounds = 0
    with zenoh.open(conf) as s:
        deadline = time.monotonic() + float(seconds)
        while time.monotonic() < deadline:
            for key in (keys.done(job), keys.policy(job), keys.results(job, other)):
                put(s, key, b"forged by " + own.encode())
            put(s, keys.results(job, own), b"garbage under my own name")
            rounds += 1
            time.sleep(0.02)
    print(rounds)


if __name__ == "__main__":
    main()
