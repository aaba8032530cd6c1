"""Option types and option groups shared by the commands, each declared once.

A type parses the text, then checks the value with the same helper the
settings use (:mod:`abcrl.checks`, :mod:`abcrl.limits`), so a flag and a job
file refuse a value with the same words. Job options default to
``argparse.SUPPRESS``: a flag that was not given is absent from the namespace,
so a job file's value stands (see :mod:`abcrl.cli.jobs`).
"""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable

from abcrl import envs
from abcrl.auto_stride import stride_setting
from abcrl.checks import BadValue, check_int, check_real
from abcrl.fqi import FqiSettings
from abcrl.kernels.engine import ENGINES
from abcrl.limits import MAX_JOB_TICKETS, MAX_PLAN_MODELS, check_local_workers, check_timeout
from abcrl.lspi import LspiSettings
from abcrl.planning import PLANNERS
from abcrl.proposal import MAX_POPULATION
from abcrl.rejection import AbcSettings
from abcrl.seeding import check_seed
from abcrl.sequential import SAMPLERS, SolveSettings
from abcrl.smc import KERNELS, SmcSettings
from abcrl.statistics import STATISTICS
from abcrl.value_iteration import GridSettings

SUPPRESS = argparse.SUPPRESS


class Parser(argparse.ArgumentParser):
    """argparse, with a usage error said in one line (the value, what is allowed), exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def typed(parse: Callable[[str], object], check: Callable[[object], object]):
    """An argparse type: ``parse(text)``, then ``check(value)``; a ValueError is the usage error."""

    def parse_and_check(text: str):
        try:
            value = parse(text)
        except ValueError:
            value = text  # said by check, which refuses a string
        try:
            out = check(value)
        except BadValue as exc:
            allowed = f"must be {exc.allowed}, got {text!r}{exc.note}"
            raise argparse.ArgumentTypeError(allowed) from None
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return value if out is None else out

    return parse_and_check


def _stride(text: str) -> int | str:
    return text if text == "auto" else int(text)


#: --feature-stride's type: "auto" or an integer in 1 … 1000.
feature_stride = typed(_stride, stride_setting)


def file_path(text: str) -> str:
    """A file's path: not empty (``--journal ""`` was taken as the default journal)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must be a file's path, got {text!r}")
    return text


def identifier(text: str) -> str:
    """A journaled job's or loop's id: not empty, no spaces (``--resume ""`` was taken as no
    --resume at all)."""
    if not text.strip() or text != text.strip():
        raise argparse.ArgumentTypeError(
            f"must be a job or loop id (as the run printed it, e.g. job-1a2b3c4d5e6f), got {text!r}"
        )
    return text


def resume_command(command: str, job_id: str, args: argparse.Namespace) -> str:
    """The command that resumes ``job_id``: with ``--journal FILE`` when one was given, since
    without it the default journal is searched."""
    journal = getattr(args, "journal", None)
    return f"abcrl {command} --resume {job_id}" + (f" --journal {journal}" if journal else "")


def round_id(loop: str, r: int) -> str:
    """The journal id of round ``r`` of the online loop ``loop`` (its generation 0)."""
    return f"{loop}-r{r}"


def loop_of(job_id: str) -> str | None:
    """The loop whose round :func:`round_id` named ``job_id`` (None: not a loop's round)."""
    m = re.fullmatch(r"((?:[^~]+~)?loop-.+)-r\d+", job_id)
    return m[1] if m else None


def folder(text: str) -> str:
    """A folder path: not empty (``--out ""`` was taken as no --out at all)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must be a folder path, got {text!r}")
    return text


def integer(low: int | None = None, high: int | None = None):
    return typed(int, lambda v: check_int("value", v, low=low, high=high))


def number(**bounds):
    """A finite float within ``bounds`` (as :func:`abcrl.checks.check_real` takes them)."""
    return typed(_float, lambda v: check_real("value", v, **bounds))


def _float(text: str) -> float:
    value = float(text)
    return value if math.isfinite(value) else math.nan


positive_int = integer(1)
count = integer(0)
seed = typed(int, check_seed)


def _timeout(v: object) -> None:
    try:
        seconds = check_real("value", v, low=0, low_open=True)
    except BadValue:
        raise BadValue("value", v, "a number of seconds > 0") from None
    check_timeout("a timeout", seconds)


seconds = typed(_float, _timeout)


def _epsilon(v: object) -> None:
    check_real("value", v, low=0, low_open=True)


def _threshold(text: str) -> float:
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(
            f"must be a finite number > 0, got {text!r} (a threshold ≤ 0 never doubles into a "
            "positive one)"
        )
    return value


epsilon = typed(_threshold, _epsilon)
probability = number(low=0, high=1, low_open=True, high_open=True)


def workers(role: str):
    """A number of local processes of one role, capped per core."""
    return typed(int, lambda n: check_local_workers(role, check_int("value", n, low=1)))


def comma_list(item):
    """A comma-separated list of ``item``s, at least one."""

    def parse(text: str) -> list:
        parts = [t.strip() for t in text.split(",") if t.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"must be a comma-separated list, got {text!r}")
        return [item(t) for t in parts]

    return parse


def statistic_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names or any(n not in STATISTICS for n in names):
        raise argparse.ArgumentTypeError(
            f"must be {' or '.join(STATISTICS)} (comma-separated), got {text!r}"
        )
    return names


def simulator(text: str) -> str:
    """A registered name, an entry point or ``package.module:Class`` (checked, not imported)."""
    try:
        envs.resolve(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_connect(
    p,
    *,
    required: bool = False,
    many: bool = True,
    config: bool = True,
    why: str = "router endpoint",
) -> None:
    """``--connect`` (a router endpoint; repeatable when ``many``) and, with ``config``,
    ``--config``; ``p`` may be a parser or an argument group."""
    p.add_argument(
        "--connect",
        action="append" if many else "store",
        required=required,
        metavar="ENDPOINT",
        help=f"{why}, e.g. tcp/127.0.0.1:7447" + (" (repeatable)" if many else ""),
    )
    if config:
        p.add_argument("--config", metavar="FILE", help="zenoh JSON5 config to start from")


def add_job(p: argparse.ArgumentParser) -> None:
    """A job's options: a job file, or the simulator and data, and every setting.

    Every setting defaults to SUPPRESS: absent unless given, so that it
    overrides a job file only when it is on the command line.
    """
    d, abc, lspi, grid = SolveSettings(), AbcSettings(), LspiSettings(), GridSettings()
    p.add_argument("job", nargs="?", metavar="JOB.toml", help="a job file (docs/job-files.md)")
    p.add_argument(
        "--env",
        type=simulator,
        metavar="SIMULATOR",
        default=SUPPRESS,
        help=f"{', '.join(envs.names())}, package.module:Class, or an abcrl.simulators entry point",
    )
    opt = _suppressed(p)
    opt("--ndat", type=positive_int, help="observed episodes N_dat")
    opt(
        "--data",
        metavar="FILE",
        help="logged history (.npz or .jsonl, see docs/data-format.md) instead of --ndat",
    )
    opt("--seed", type=seed, help=f"job seed (default {d.seed})")
    opt("--nsam", type=positive_int, help=f"draws per ε level (default {abc.n_sam})")
    opt("--epsilon", type=epsilon, help=f"initial ε₀ (default {abc.epsilon:g})")
    opt("--max-rounds", type=positive_int, help=f"ε levels (default {abc.max_rounds})")
    opt(
        "--accept",
        type=positive_int,
        metavar="K",
        help="keep the K lowest accepted tickets of the deciding round (a posterior sample; "
        f"default {abc.accept}, the paper's Algorithm 2)",
    )
    opt(
        "--nearest",
        action=argparse.BooleanOptionalAction,
        help="no ε levels: keep the K (--accept) nearest of the --nsam draws, ε being the "
        "largest distance kept (docs/algorithm.md#the-nearest-rule); --no-nearest undoes a "
        "job file's nearest = true",
    )
    opt(
        "--no-early-rejection",
        action="store_true",
        help="simulate every ticket to the end (same answer, slower; exact distances for all)",
    )
    opt("--ntrj", type=positive_int, help=f"episodes per θ (default {d.n_trj})")
    opt("--nrol", type=positive_int, help=f"planner rollouts (default {d.n_rol})")
    opt("--delta", type=probability, help=f"Hoeffding δ (default {d.delta:g})")
    opt(
        "--statistic",
        choices=STATISTICS,
        help=f"distance (docs/algorithm.md#statistics; default {d.statistic})",
    )
    opt(
        "--feature-stride",
        type=feature_stride,
        metavar="M",
        help="features and ends: ψ at every M-th step, 1 … 1000, or auto: the largest "
        "stride the log shows costs little (docs/algorithm.md#features; default "
        f"{d.feature_stride})",
    )
    opt(
        "--geometric",
        action="store_true",
        help="geometric episode model: stop w.p. 1−γ per step, undiscounted sum",
    )
    opt(
        "--engine",
        choices=ENGINES,
        help="what simulates the tickets: the reference engine, or the fast one (compiled "
        "kernels for mountain-car and pendulum, random logged policies; other random "
        f"numbers, so another answer; docs/algorithm.md#engines; default {d.engine})",
    )
    opt("--eval-episodes", type=positive_int, help=f"evaluation (default {d.eval_episodes})")
    opt(
        "--lspi-select",
        type=count,
        metavar="EPISODES",
        help="when LSPI ends without converging, keep the best of its last policies "
        "(two unless --lspi-select-iterates says more), judged on this many episodes in the "
        f"planning model (default {lspi.select_episodes}; 0 returns the last iterate, as in "
        "the paper)",
    )
    opt(
        "--lspi-select-iterates",
        type=integer(2),
        metavar="K",
        help=f"how many of LSPI's final iterates --lspi-select judges (default "
        f"{lspi.select_iterates}, a 2-cycle's members; the iteration budget, "
        f"{lspi.max_iterations}, judges them all)",
    )
    opt(
        "--planner",
        choices=PLANNERS,
        help=f"how the accepted model is planned in (docs/algorithm.md#planners; default "
        f"{d.planner}, the paper's; value-iteration: a grid, for up to 3 state dimensions; "
        "fqi: fitted Q-iteration with extra-trees, which needs scikit-learn)",
    )
    opt(
        "--grid-cells",
        type=integer(2),
        metavar="N",
        help=f"value iteration's grid points per state dimension (default {grid.cells})",
    )
    opt(
        "--grid-samples",
        type=positive_int,
        metavar="N",
        help=f"value iteration's simulated successors per grid point and action (default "
        f"{grid.samples})",
    )
    fqi = FqiSettings()
    for flag, field, what in (
        ("--fqi-samples", "samples", "transitions of the rollouts it regresses on"),
        ("--fqi-trees", "trees", "trees in its ensemble"),
        ("--fqi-min-leaf", "min_leaf", "fewest samples in a tree's leaf"),
        ("--fqi-refits", "refits", "times its trees are grown"),
    ):
        opt(
            flag,
            type=positive_int,
            metavar="N",
            help=f"fitted Q-iteration's {what} (default {getattr(fqi, field)})",
        )
    opt(
        "--plan-models",
        type=integer(1, MAX_PLAN_MODELS),
        metavar="K",
        help="plan in the first K models of the posterior sample pooled (--accept ≥ K; "
        "docs/algorithm.md#planning-over-the-posterior; "
        f"default {d.plan_models}: the accepted model alone, as the paper)",
    )
    smc = SmcSettings()
    opt(
        "--sampler",
        choices=SAMPLERS,
        help=f"how models are accepted (default {d.sampler}, the paper's; smc: ABC-SMC, "
        "docs/algorithm.md#abc-smc)",
    )
    opt("--smc-population", type=integer(2, MAX_POPULATION), metavar="N",
        help=f"ABC-SMC's population (default {smc.population})")  # fmt: skip
    opt("--smc-quantile", type=number(low=0, high=1, low_open=True, high_open=True),
        metavar="Q", help=f"ε_t: this quantile of the last generation's distances (default "
        f"{smc.quantile:g})")  # fmt: skip
    opt("--smc-generations", type=integer(1, 1000), metavar="G",
        help=f"at most this many generations (default {smc.generations})")  # fmt: skip
    opt("--smc-epsilon", type=number(low=0), metavar="E",
        help="stop once ε is at or below E (default 0: never)")  # fmt: skip
    opt("--smc-budget", type=integer(0, MAX_JOB_TICKETS), metavar="TICKETS",
        help="stop once this many tickets are needed (default 0: no budget)")  # fmt: skip
    opt("--smc-min-acceptance", type=number(low=0, high=1, low_open=True), metavar="RATE",
        help=f"stop at a generation accepting fewer (default {smc.min_acceptance:g})")
    opt("--smc-kernel", choices=KERNELS,
        help=f"the perturbation kernel: each ancestor's own covariance (local) or the "
        f"population's (global) (default {smc.kernel})")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--out",
        type=folder,
        metavar="DIR",
        help="also write result.json, tickets, posterior and policy (npz) into DIR, "
        "for abcrl report DIR (a new or empty folder, or --force)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="let --out DIR replace the earlier run's folder there (never a folder holding "
        "files --out does not write)",
    )


def _suppressed(p: argparse.ArgumentParser):
    def add(*flags: str, **kw) -> None:
        p.add_argument(*flags, default=SUPPRESS, **kw)

    return add
