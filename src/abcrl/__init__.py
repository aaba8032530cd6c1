"""abcrl: likelihood-free Bayesian reinforcement learning (ABC-RL, ICML 2013).

The computation lives here, numpy and scipy only: simulators (:mod:`abcrl.envs`),
priors, policies, batched rollouts, the Hoeffding statistic, tickets, ABC-RL
with ε doubling and LSPI. ``abcrl.solve.solve`` runs the whole experiment in
one process: the sequential reference the distributed service reproduces.
"""

from abcrl.blas import pin_process
from abcrl.rejection import AbcResult, AbcSettings, NoModelAccepted, abc_rl, abc_rl_sample
from abcrl.tickets import TicketJob, TicketResults, compute_tickets

pin_process()  # at import, before any service starts a thread: see abcrl.blas

__version__ = "0.1.0"

__all__ = [
    "AbcResult",
    "AbcSettings",
    "NoModelAccepted",
    "TicketJob",
    "TicketResults",
    "abc_rl",
    "abc_rl_sample",
    "compute_tickets",
]
