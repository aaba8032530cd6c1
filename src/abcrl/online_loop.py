"""ABC-Thompson sampling round by round: the online loop the paper frames ABC-RL as.

Round r (1 … R):

1. ABC-RL on every episode so far, each logged policy simulated and compared
   with its own episodes (abcrl.tickets);
2. plan in the accepted model (Thompson's draw from the approximate posterior);
3. act M episodes in the real environment with that policy (ε-greedy with
   ``explore``), and append them to the log with the policy that made them.

Each round is an ordinary ``solve`` job with seed :func:`round_seed` (job seed,
r), so a round's answer depends on the loop's seed and its data alone, on a
cluster as in one process; a notebook can call :meth:`OnlineLoop.step` round by
round. The real environment here is the simulator at θ* (a gymnasium
environment at its own constants); a real system is driven by hand instead
(docs/online.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from abcrl.checks import check_choice, check_int, check_real
from abcrl.envs.base import Simulator
from abcrl.fqi import max_tree_nodes
from abcrl.history import join
from abcrl.limits import MAX_LOGGED_VALUES, check_data_size
from abcrl.policies import EpsilonGreedyPolicy, Policy
from abcrl.priors import Prior
from abcrl.rollout import Episodes, episodes_in_model, log_horizon
from abcrl.seeding import Purpose, check_seed, stream
from abcrl.sequential import SolveSettings, observe, policy_from_record, solve


@dataclass(frozen=True)
class OnlineSettings:
    """The loop's own knobs; every other setting is the rounds' SolveSettings."""

    rounds: int  # R
    episodes: int  # M, acted per round in the real environment
    explore: float = 0.0  # ε of the deployed ε-greedy policy (0: greedy)
    #: The optimal value per episode, when known: regret is counted against it.
    optimum: float | None = None
    #: Which policy a round deploys: "planned", the policy planned in the accepted
    #: model (the paper's Thompson step), or "best", the better in that model of
    #: the planned policy and LSPI on the log, judged on ``judge_episodes``.
    deploy: str = "best"
    judge_episodes: int = 200

    def __post_init__(self) -> None:
        check_int("rounds", self.rounds, low=1, high=10_000)
        check_int("episodes", self.episodes, low=1)
        check_real("explore", self.explore, low=0, high=1)
        if self.optimum is not None:
            check_real("optimum", self.optimum)
        check_choice("deploy", self.deploy, DEPLOY)
        check_int("judge_episodes", self.judge_episodes, low=1, high=100_000)


#: OnlineSettings.deploy's choices.
DEPLOY = ("best", "planned")


def round_seed(seed: int, r: int) -> int:
    """Round r's job seed: drawn from (seed, ONLINE, r), so no two rounds share streams."""
    return int(stream(check_seed(seed), Purpose.ONLINE, r).integers(2**63))


#: Runs one round's job: (simulator, the round's settings, prior, data, round) → solve's result.
Solver = Callable[[Simulator, SolveSettings, "Prior | None", Episodes, int], dict]


def solve_locally(
    sim: Simulator, settings: SolveSettings, prior: Prior | None, data: Episodes, r: int
) -> dict:
    return solve(sim, settings, prior, data=data)


#: The policies a round may deploy, as a solve result's ``values`` names them.
CANDIDATES = ("abc_lspi", "lspi")


def policy_of(result: dict[str, Any], name: str = "abc_lspi") -> Policy:
    """A policy a solve result returned: the one planned in the accepted model (its
    ``policy`` record) or LSPI's on the log (``lspi_policy``)."""
    return policy_from_record(result["policy"] if name == "abc_lspi" else result["lspi_policy"])


class OnlineLoop:
    """The loop, one :meth:`step` per round; :attr:`data` is the log so far.

    ``data`` is the starting log (default: ``settings.n_dat`` episodes of the
    uniformly random policy, drawn as ``solve`` draws them); ``solver`` runs a
    round's job (default: in this process; abcrl.cli.online passes a cluster's).
    """

    def __init__(
        self,
        sim: Simulator,
        settings: SolveSettings,
        online: OnlineSettings,
        *,
        prior: Prior | None = None,
        data: Episodes | None = None,
        solver: Solver = solve_locally,
    ) -> None:
        self.sim, self.settings, self.online, self.prior = sim, settings, online, prior
        self.solver = solver
        final = (data.utility.size if data is not None else settings.n_dat) + (
            online.rounds * online.episodes
        )
        try:
            check_data_size(n_dat=final, horizon=settings.horizon)  # the log's final size
        except ValueError as exc:
            raise ValueError(
                f"the log after {online.rounds} rounds of {online.episodes} episodes holds "
                f"{final:,} episodes: {exc}"
            ) from None
        if data is not None and data.transitions is not None:
            if data.transitions.state.shape[1] != sim.state_dim:
                raise ValueError(f"the log's states are not {sim.name}'s ({sim.state_dim}-D)")
        if settings.engine == "fast" and online.rounds > 1:
            raise ValueError(
                "the online loop logs each round's deployed policy, and the fast engine "
                "simulates uniformly random logged policies only: use --engine reference "
                "(or --rounds 1)"
            )
        start = 1 if data is None or data.policy is None else int(np.unique(data.policy).size)
        if start + online.rounds - 1 > settings.n_trj:  # each round logs a policy of its own
            raise ValueError(
                f"N_trj = {settings.n_trj} cannot give each of the up to "
                f"{start + online.rounds - 1} logged policies of round {online.rounds} a "
                f"simulated episode; raise --ntrj to at least {start + online.rounds - 1}"
            )
        if settings.planner == "value-iteration":  # each round logs its grid policy's table
            per_round = sim.n_actions * settings.grid.cells**sim.state_dim
            if online.rounds * per_round > MAX_LOGGED_VALUES:
                raise ValueError(
                    f"{online.rounds} rounds would log {online.rounds} grid policies of "
                    f"{per_round:,} Q values each, over the {MAX_LOGGED_VALUES:,} a job carries: "
                    f"at most {MAX_LOGGED_VALUES // per_round} rounds at --grid-cells "
                    f"{settings.grid.cells}"
                )
        if settings.planner == "fqi":  # each round logs its forest: a row of 3 a node
            per_round = 4 * settings.fqi.trees * max_tree_nodes(
                settings.fqi.samples, settings.fqi.min_leaf
            )
            if online.rounds * per_round > MAX_LOGGED_VALUES:
                raise ValueError(
                    f"--rounds {online.rounds} would log as many forest policies of up to "
                    f"{per_round:,} values each, over the {MAX_LOGGED_VALUES:,} a job carries: "
                    "lower --fqi-trees or --fqi-samples, or raise --fqi-min-leaf (e.g. "
                    f"--fqi-trees 4 --fqi-samples {MAX_LOGGED_VALUES // (4 * 4 * online.rounds)})"
                )
        if data is None:
            data = observe(
                sim, settings.n_dat, settings.seed, horizon=settings.horizon, gamma=settings.gamma
            )
        self.data = data
        #: The loop's episodes are as long as its log's: H, or the step count the log cut
        #: its episodes at, so that every round's log is cut at one (abcrl.rollout).
        self.acting_horizon = log_horizon(data.length, data.terminated, settings.horizon)
        self.rounds: list[dict[str, Any]] = []
        self.results: list[dict[str, Any]] = []
        self.policy: Policy | None = None
        #: The last deployed policy, greedy, and its value when it was chosen.
        self._greedy: tuple[Policy, float] | None = None
        self._regret = 0.0
        self._seconds = 0.0

    @property
    def done(self) -> bool:
        return len(self.rounds) >= self.online.rounds

    def round_settings(self, r: int) -> SolveSettings:
        """Round r's job: the loop's settings on the log so far, with round r's seed."""
        return replace(
            self.settings, n_dat=int(self.data.utility.size), seed=round_seed(self.settings.seed, r)
        )

    def step(self) -> dict[str, Any]:
        """Run the next round; returns its record (as ``rounds`` in :meth:`summary` holds it)."""
        if self.done:
            raise RuntimeError(f"the loop has run its {self.online.rounds} rounds")
        r = len(self.rounds) + 1
        t0 = time.perf_counter()
        st = self.round_settings(r)
        result = self.solver(self.sim, st, self.prior, self.data, r)
        candidates = {name: policy_of(result, name) for name in CANDIDATES}
        values = dict(result["values"])
        if self._greedy is not None:  # last round's, with the value it was measured at
            candidates["previous"], values["previous"] = self._greedy
        chosen, judged = self._choose(result, st, candidates)
        explore = self.online.explore
        greedy = candidates[chosen]
        self._greedy = (greedy, values[chosen])
        deployed = EpsilonGreedyPolicy(greedy, explore) if explore > 0 else greedy
        acted = observe(
            self.sim, self.online.episodes, st.seed, horizon=self.acting_horizon,
            gamma=st.gamma, policy=deployed,
        )  # fmt: skip
        episodes_before = int(self.data.utility.size)
        self.data = join([self.data, acted])
        self.policy = deployed
        seconds = time.perf_counter() - t0
        self._seconds += seconds
        record = self._record(
            r, episodes_before, result, acted, seconds, chosen, judged, values[chosen]
        )
        self.rounds.append(record)
        self.results.append(result)
        return record

    def _choose(
        self, result: dict, st: SolveSettings, candidates: dict[str, Policy]
    ) -> tuple[str, dict[str, float]]:
        """Which of the round's ``candidates`` to deploy, and each one's mean utility in the
        accepted model (common random numbers; ties to the planned policy). Judged in
        the model drawn from the posterior, never in the real environment."""
        if self.online.deploy == "planned":
            return "abc_lspi", {}
        theta = np.asarray(result["accepted"]["theta"], dtype=np.float64)
        judged = {}
        for name, policy in candidates.items():
            ep = episodes_in_model(
                self.sim, theta, self.online.judge_episodes, policy,
                stream(st.seed, Purpose.PLAN, 2), horizon=st.horizon, gamma=st.gamma,
            )  # fmt: skip
            judged[name] = float(ep.utility.mean())
        best = max(judged, key=lambda name: (judged[name], name == "abc_lspi"))
        return best, judged

    def _record(
        self, r: int, before: int, result: dict, acted: Episodes, seconds: float,
        deployed: str, judged: dict[str, float], value: float,
    ) -> dict[str, Any]:  # fmt: skip
        theta = np.asarray(result["posterior"]["theta"], dtype=np.float64)
        record: dict[str, Any] = {
            "round": r,
            "episodes": before,  # what the round's ABC saw
            "seed": result["seed"],
            "accepted": result["accepted"],
            "posterior": {
                "mean": theta.mean(axis=0).tolist(),
                "sd": theta.std(axis=0).tolist(),
                "size": int(theta.shape[0]),
            },
            "epsilon": result["epsilon"],
            # The deployed policy's (greedy); for "previous", as measured when first chosen.
            "value": value,
            "deployed": deployed,  # "abc_lspi", "lspi" or "previous"
            "judged": judged,  # each candidate's mean utility in the accepted model
            "planned": result["values"]["abc_lspi"],  # ABC-LSPI's policy's
            "lspi": result["values"]["lspi"],  # LSPI on the same log
            "realised": float(acted.utility.mean()),  # the round's own M episodes
            "seconds": seconds,
            "timing": {k: v for k, v in result["seconds"].items() if k != "total"},
        }
        record["tickets_simulated"] = result["tickets_simulated"]  # the round's ABC work
        if "smc" in result:  # ABC-SMC: each generation's ε, simulations and acceptance
            record["smc"] = result["smc"]
        if "statistic_features" in result:  # ψ's stride: chosen per round from its log
            record["feature_stride"] = result["statistic_features"]["stride"]
        if "diagnostics" in result:  # the round's inference checks (abcrl.diagnostics)
            record["diagnostics"] = result["diagnostics"]
        if self.online.optimum is not None:
            self._regret += float(np.sum(self.online.optimum - acted.utility))
            record["regret"] = self._regret
        return record

    @property
    def greedy(self) -> Policy | None:
        """The last round's deployed policy without its exploration (what policy.npz holds)."""
        return None if self._greedy is None else self._greedy[0]

    def run(self) -> dict[str, Any]:
        """Every round left; returns :meth:`summary`."""
        while not self.done:
            self.step()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """``{"env", "seed", "rounds", "policy", "seconds"}`` plus the loop's settings."""
        return {
            "env": self.sim.name,
            "seed": self.settings.seed,
            "params": list(self.sim.param_names),
            "theta_star": list(self.sim.theta_star),
            "online": {
                "rounds": self.online.rounds,
                "episodes": self.online.episodes,
                "explore": self.online.explore,
                "optimum": self.online.optimum,
                "deploy": self.online.deploy,
            },
            "rounds": self.rounds,
            "policy": None if self.policy is None else self.policy.to_dict(),
            "seconds": self._seconds,
        }
