"""abcrl: likelihood-free Bayesian reinforcement learning (ABC-RL, ICML 2013).

The computation lives here, numpy and scipy only: simulators (:mod:`abcrl.envs`),
priors, policies, batched rollouts, the Hoeffding statistic, tickets, ABC-RL
with ε doubling and LSPI. ``abcrl.sequential.solve`` runs the whole experiment in
one process: the sequential reference the distributed service reproduces.
"""

from abcrl.blas import pin_process
from abcrl.code_id import code_id as _read_code_id
from abcrl.rejection import AbcResult, AbcSettings, NoModelAccepted, abc_rl, abc_rl_sample
from abcrl.tickets import TicketJob, TicketResults, compute_tickets

pin_process()  # at import, before any service starts a thread: see abcrl.blas
_read_code_id()  # the sources this process runs, read now: see abcrl.code_id

#: The Python API (abcrl.api, docs/python.md), imported on first use: the core does not
#: import the layers above it, and `import abcrl` stays light.
_API = ("solve", "load", "online", "LocalCluster", "Result", "Posterior", "Online")


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module("abcrl.api"), name)
    raise AttributeError(f"module 'abcrl' has no attribute {name!r}")

__version__ = "0.1.0"

__all__ = [
    *_API,
    "AbcResult",
    "AbcSettings",
    "NoModelAccepted",
    "TicketJob",
    "TicketResults",
    "abc_rl",
    "abc_rl_sample",
    "compute_tickets",
]
