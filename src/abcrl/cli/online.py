"""``abcrl online``: the ABC-Thompson loop (abcrl.online_loop) on a cluster, a local one by default.

Each round is a cluster job of its own, journaled as ``LOOP-rR``. ``--resume LOOP``
runs the loop again from its journaled record: a finished round gives its
journaled result (and its acted episodes again, which depend on that result and
the seed alone), the interrupted round resumes its tickets, the rest run anew.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import uuid
from pathlib import Path

from abcrl import envs
from abcrl.cli import options
from abcrl.cli.jobs import (
    UsageError,
    check_job_source,
    file_sha256,
    given,
    journaled_simulator,
    load_data,
    resolve_job,
    resume_conflict,
    say_notes,
)
from abcrl.cli.run import add_cluster, as_coordinator, cluster_session
from abcrl.diagnostics import summary_line
from abcrl.files.datafile import DataFileError, save_history
from abcrl.files.journal import Journal, JournalError
from abcrl.files.outdir import OutDirError, check_out, save_policy, write_folder
from abcrl.net import keys
from abcrl.net.session import ConnectError, client_config, config_owner
from abcrl.online_loop import DEPLOY, OnlineLoop, OnlineSettings
from abcrl.priors import prior_from_spec
from abcrl.rejection import NoModelAccepted
from abcrl.sequential import SolveSettings
from abcrl.services.coordinator.api import check_same_code, smc_run_of, solve_on_cluster
from abcrl.services.coordinator.errors import JobRefused, JobTimeout, JobUnsendable
from abcrl.user_errors import SimulatorError


def add(sub) -> None:
    p = sub.add_parser(
        "online",
        help="the online loop: ABC, plan, act, append, round after round (on a cluster)",
        description="ABC-Thompson sampling: each round runs ABC-RL on every episode so far "
        "(each under its own policy), plans in the accepted model, acts --episodes episodes "
        "in the real environment with that policy and appends them. Runs on a local cluster "
        "unless --connect is given; every round is journaled (--resume LOOP_ID).",
        allow_abbrev=False,
    )
    options.add_job(p)
    p.add_argument("--rounds", type=options.integer(1, 10_000), default=options.SUPPRESS,
                   help="rounds R")  # fmt: skip
    p.add_argument("--episodes", type=options.positive_int, default=options.SUPPRESS,
                   help="episodes M acted in the real environment per round")  # fmt: skip
    p.add_argument(
        "--explore", type=options.number(low=0, high=1), default=options.SUPPRESS,
        help="act ε-greedily with this ε (default 0: the planned policy itself)",
    )  # fmt: skip
    p.add_argument(
        "--optimum", type=options.number(), default=options.SUPPRESS,
        help="the optimal value per episode, if known: regret is counted against it",
    )  # fmt: skip
    p.add_argument(
        "--deploy", choices=DEPLOY, default=options.SUPPRESS,
        help="best: deploy the better, in the accepted model, of the planned policy and LSPI "
        "on the log (default); planned: the planned policy, the paper's Thompson step",
    )  # fmt: skip
    add_cluster(p, "loop")
    for action in p._actions:  # add_job's --out says what solve writes
        if action.dest == "out":
            action.help = "also write online.json, history.npz, policy.npz, online.png into DIR"
        if action.dest in ("rounds", "episodes"):
            action.help += " (required)"
    p.set_defaults(func=online)


def online(args: argparse.Namespace) -> int:
    if args.connect and (given(args, "samplers") or given(args, "planners")):
        args.error("--samplers and --planners size a local cluster: not with --connect")
    if args.resume:
        if args.job or any(given(args, d) for d in ("env", "ndat", "data")):
            args.error(
                "--resume LOOP_ID takes the loop's own settings: drop --env, --ndat, --data "
                "and the job file"
            )
    else:
        check_job_source(args, "a job file")
        missing = [f"--{d}" for d in ("rounds", "episodes") if not given(args, d)]
        if missing:
            args.error(f"the following arguments are required: {', '.join(missing)}")
    return as_coordinator(args, "online", _online)


def _new_loop(args: argparse.Namespace, owner: str | None) -> tuple[OnlineLoop, dict]:
    """The loop the flags describe, and the record every round's journal entry keeps."""
    try:
        sim, settings, prior, data, data_path = resolve_job(args)
        on = OnlineSettings(
            rounds=args.rounds, episodes=args.episodes,
            explore=getattr(args, "explore", 0.0), optimum=getattr(args, "optimum", None),
            deploy=getattr(args, "deploy", "best"),
        )  # fmt: skip
        loop = OnlineLoop(sim, settings, on, prior=prior, data=data)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    record = {
        # under the coordinator's name, as its jobs (the TLS ACL's rule: abcrl.net.keys)
        "loop": keys.owned(f"loop-{uuid.uuid4().hex[:12]}", owner),
        "env": envs.spec_of(sim),
        "simulator_config": envs.config_of(sim),
        "settings": settings.to_dict(),
        "prior": None if prior is None else prior.to_spec(),
        "data": None,
        "online": {
            "rounds": on.rounds,
            "episodes": on.episodes,
            "explore": on.explore,
            "optimum": on.optimum,
            "deploy": on.deploy,
        },
    }
    if data_path:
        record["data"] = {"path": str(Path(data_path).resolve()), "sha256": file_sha256(data_path)}
    return loop, record


def _resumed_loop(args: argparse.Namespace, journal: Journal) -> tuple[OnlineLoop, dict]:
    known = {j["id"] for j in journal.jobs()}
    if options.round_id(args.resume, 1) not in known:
        run_id = smc_run_of(args.resume)  # ABC-SMC's generation g ≥ 1: its job
        loop = options.loop_of(run_id)
        if loop is not None and options.round_id(loop, 1) in known:
            what = "a round of" if args.resume in known else "not a round of"
            raise UsageError(
                f"--resume {args.resume}: that is {what} the loop {loop}; resume the loop: "
                f"{options.resume_command('online', loop, args)}"
            )
        if args.resume in known:  # a job of abcrl run
            raise UsageError(
                f"--resume {args.resume}: that is a job, not a loop; resume it with "
                f"{options.resume_command('run', run_id, args)}"
            )
        raise UsageError(f"--resume {args.resume}: no loop of that id in {journal.path}")
    first = journal.load(options.round_id(args.resume, 1))
    record = first.run.get("online_loop")
    sim = journaled_simulator(f"loop {args.resume}", record)
    try:
        settings = SolveSettings.from_dict(record["settings"])
        prior = prior_from_spec(record["prior"]) if record.get("prior") else None
        on = OnlineSettings(**{"deploy": "planned", **record["online"]})  # older loops: planned
        data = None
        if record.get("data"):
            path, notes = record["data"]["path"], []
            data = load_data(path, sim, settings, notes)
            if file_sha256(path) != record["data"]["sha256"]:
                raise UsageError(
                    f"loop {args.resume}: the data file {path!r} changed since the loop started; "
                    "it cannot be resumed"
                )
            say_notes(notes)
    except DataFileError as exc:
        raise UsageError(str(exc)) from None
    except UsageError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise JournalError(
            f"loop {args.resume}: its journaled record is unusable: {exc!r}"
        ) from None
    if conflict := resume_conflict(args, settings, "loop") or _loop_conflict(args, on):
        raise UsageError(conflict)
    return OnlineLoop(sim, settings, on, prior=prior, data=data), record


def _loop_conflict(args: argparse.Namespace, on: OnlineSettings) -> str | None:
    """As resume_conflict, for the loop's own flags: a given one must equal the journal's."""
    for dest in ("rounds", "episodes", "explore", "optimum", "deploy"):
        if given(args, dest) and getattr(args, dest) != getattr(on, dest):
            return (
                f"--{dest} {getattr(args, dest)} differs from loop {args.resume}'s journaled "
                f"setting ({dest} = {getattr(on, dest)!r}); --resume runs the loop as "
                "journaled: drop the flag"
            )
    return None


def _online(args: argparse.Namespace, log, journal: Journal | None) -> int:
    conf = client_config(args.connect or [], config_file=args.config)  # ConfigError now
    if args.resume and journal is None:
        raise UsageError("--resume needs the journal; drop --no-journal")
    if getattr(args, "out", None):
        check_out(args.out, force=args.force)
    if args.resume:
        loop, record = _resumed_loop(args, journal)
    else:
        loop, record = _new_loop(args, config_owner(conf))
    loop_id = record["loop"]
    known = {j["id"] for j in journal.jobs()} if journal is not None else set()
    journaled = [f"{loop_id}-r1" in known]

    def announce(job_id: str) -> None:  # round 1's job holds the loop's record: resumable
        if journal is not None and not journaled[0]:
            journaled[0] = True
            print(f"abcrl online: loop {loop_id} journaled in {journal.path} (after a crash: "
                  f"{options.resume_command('online', loop_id, args)})", file=sys.stderr,
                  flush=True)  # fmt: skip

    extra = {"workers": {}, "refused": {}}

    def solver(sim, st, prior, data, r):
        job_id = options.round_id(loop_id, r)
        resume = None
        if job_id in known:
            jj = journal.load(job_id)
            if jj.finished:
                check_same_code(jj)  # its result is that code's numbers
                return jj.result
            journal.lock(job_id)
            resume = jj
        result = solve_on_cluster(
            session, sim, st, log, data=data, prior=prior, journal=journal, resume=resume,
            job_id=job_id, timeout=args.timeout, plan_timeout=args.plan_timeout, on_start=announce,
            run_record={"env": envs.spec_of(sim), "settings": st.to_dict(),
                        "online_loop": record, "round": r},
        )  # fmt: skip
        for k in ("workers", "refused"):
            extra[k].update(result.pop(k))
        for k in ("job", "dropped", "journal"):
            result.pop(k)
        if journal is not None:
            journal.finish(job_id, result)
        return result

    loop.solver = solver
    t0 = time.perf_counter()
    try:
        with cluster_session(args, loop.sim, loop.data) as session:
            while not loop.done:
                rnd = loop.step()
                print(_progress(rnd, loop), file=sys.stderr, flush=True)
    except (ConnectError, NoModelAccepted, JobTimeout, JobRefused) as exc:
        print(f"abcrl online: round {len(loop.rounds) + 1}: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, JobRefused) and exc.job_fault else 1  # 2: as solve says
    except (SimulatorError, JobUnsendable) as exc:  # e.g. a round's features pilot: as solve
        print(f"abcrl online: round {len(loop.rounds) + 1}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        resume = options.resume_command("online", loop_id, args)
        again = f"; {resume} goes on" if journaled[0] else ""
        print(f"abcrl online: interrupted in round {len(loop.rounds) + 1}{again}",
              file=sys.stderr)  # fmt: skip
        return 130
    summary = loop.summary()
    summary["loop"] = loop_id
    summary["seconds"] = time.perf_counter() - t0
    summary.update(extra)
    written = _write_out(args.out, loop, summary) if getattr(args, "out", None) else True
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(f"abcrl online  env={summary['env']}  seed={summary['seed']}  loop={loop_id}: "
              f"{len(loop.rounds)} rounds in {summary['seconds']:.1f} s")  # fmt: skip
    return 0 if written else 1


def _progress(rnd: dict, loop: OnlineLoop) -> str:
    names = loop.sim.param_names
    post = ", ".join(
        f"{n} {m:.4g}±{s:.2g}"
        for n, m, s in zip(names, rnd["posterior"]["mean"], rnd["posterior"]["sd"], strict=True)
    )
    return (
        f"  round {rnd['round']}/{loop.online.rounds}: {rnd['episodes']} episodes, "
        f"ε {rnd['epsilon']:.3g}{_stride(rnd)}, value {rnd['value']:.2f} ({_deployed(rnd)}), "
        "realised "
        f"{rnd['realised']:.2f}, {rnd['seconds']:.1f} s; posterior of {rnd['posterior']['size']}: "
        f"{post}" + (f"; {summary_line(rnd['diagnostics'])}" if "diagnostics" in rnd else "")
    )


def _stride(rnd: dict) -> str:
    """", ψ every 4 steps" for a features round whose log chose a stride."""
    m = rnd.get("feature_stride", 1)
    return "" if m == 1 else f", ψ every {m} steps"


def _deployed(rnd: dict) -> str:
    """Which policy acted: "planned; LSPI -40.15" or "LSPI on the log; planned -41.50"."""
    if rnd["deployed"] == "lspi":
        return f"LSPI on the log; planned {rnd['planned']:.2f}"
    if rnd["deployed"] == "previous":
        return f"last round's policy; planned {rnd['planned']:.2f}"
    return f"planned; LSPI {rnd['lspi']:.2f}"


def _write_out(out: str, loop: OnlineLoop, summary: dict) -> bool:
    """DIR/online.json, history.npz (every episode with its policy: the log to go on
    from), policy.npz (the last round's deployed policy, greedy), online.png."""
    from abcrl.experiments import plots  # matplotlib only when a folder is asked for

    def fill(tmp: Path) -> None:
        (tmp / "online.json").write_text(json.dumps(summary, indent=1))
        save_history(tmp / "history.npz", loop.data)
        save_policy(tmp / "policy.npz", loop.greedy)
        try:
            plots.online(summary, tmp / "online.png")
        except RuntimeError as exc:  # no matplotlib: the rest is still worth having
            print(f"abcrl online: no online.png: {exc}", file=sys.stderr)

    try:
        write_folder(out, fill)
    except OutDirError as exc:
        print(f"abcrl online: {exc}", file=sys.stderr)
        return False
    return True
