"""Logged histories on disk: the observed episodes ``--data FILE`` reads.

Two formats hold the same thing, per episode the visited states, the actions
taken and the rewards received (see docs/data-format.md):

- JSON Lines (``.jsonl``): one object per episode,
  ``{"states": [[…], …], "actions": [...], "rewards": [...], "terminal": true}``
  with one more state than actions (the state after the last action);
- NumPy (``.npz``): ``states`` (Σ(T_i + 1), D), ``actions`` (Σ T_i),
  ``rewards`` (Σ T_i), ``lengths`` (N) = T_i, ``terminal`` (N).

``terminal`` says the episode ended inside the environment (its last
transition does not bootstrap); false means the log was cut.

A job loads its log with its horizon H (459 steps for γ = 0.99): longer
episodes are cut at H, as the simulated episodes they are compared with are.
Otherwise an episode that ended at step 600 would look to ``ends`` like one
that ended where the simulator never lets one end. ``notes`` says how many
were cut.

Version 2 also says which known policy produced each episode: a list of
policies (as :meth:`abcrl.policies.Policy.to_dict` writes them) and, per
episode, the index of its policy. In ``.jsonl`` the first line is the header
``{"abcrl_history": 2, "policies": [...]}`` and episodes carry ``"policy": i``;
in ``.npz`` the arrays ``version`` (2), ``policies`` (the list as JSON text)
and ``policy`` (N). A file without them (version 1) is of the uniformly
random policy, as every file before version 2 was.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from abcrl.allow import ANY, Allow
from abcrl.envs.base import Simulator
from abcrl.files.atomic import atomic_path
from abcrl.limits import MAX_LOGGED_VALUES
from abcrl.plain import count_values
from abcrl.policies import (
    EpsilonGreedyPolicy,
    ForestGreedyPolicy,
    GridGreedyPolicy,
    LinearGreedyPolicy,
    PlannedPolicy,
    Policy,
    RandomPolicy,
    policy_from_dict,
)
from abcrl.rollout import Episodes, Transitions, log_horizon

MAX_EPISODES = 1_000_000
#: The format written; version 1 files (no policies) still load.
VERSION = 2
MAX_POLICIES = 1024


class DataFileError(ValueError):
    """A data file that cannot be used; the message names the place and the problem."""


def steps_compared(episodes: Episodes, horizon: int) -> int:
    """The step count a job simulates to compare with ``episodes`` once it has cut them at
    ``horizon`` as it loads them (abcrl.rollout.log_horizon; ValueError if several)."""
    length = episodes.length
    return log_horizon(
        np.minimum(length, horizon), episodes.terminated & (length <= horizon), horizon
    )


def load_history(
    path: str | Path,
    sim: Simulator,
    *,
    gamma: float,
    allow: Allow = ANY,
    horizon: int | None = None,
    notes: list[str] | None = None,
) -> Episodes:
    """The file's episodes, checked against ``sim``, with their policies (DataFileError).

    Given a ``horizon``, longer episodes are cut there and a line saying so is
    appended to ``notes``. A user's policy class is imported only where ``allow``
    permits its module.
    """
    path = Path(path)
    if path.is_dir():
        raise DataFileError(f"{path}: is a directory, not a data file")
    if not path.is_file():
        raise DataFileError(f"{path}: no such file")
    if path.suffix not in (".npz", ".jsonl", ".ndjson"):
        raise DataFileError(f"{path}: unknown format {path.suffix!r}; allowed: .npz, .jsonl")
    try:
        episodes, policies = _read_npz(path) if path.suffix == ".npz" else _read_jsonl(path)
    except PermissionError:
        raise DataFileError(f"{path}: cannot read it (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    if not episodes:
        raise DataFileError(f"{path}: no episodes")
    pols = _policies(path, policies, sim, allow)
    index = np.array([e[5] for e in episodes], dtype=np.int64)
    bad = np.flatnonzero((index < 0) | (index >= len(pols)))
    if bad.size:
        where = episodes[bad[0]][0]
        listed = (
            f"the file lists {len(pols)}, numbered 0 … {len(pols) - 1}"
            if policies is not None
            else "a file without a policies header has one, 0 (the uniformly random one)"
        )
        raise DataFileError(f"{where}: policy {index[bad[0]]} is not one of its policies: {listed}")
    data, cut = _to_episodes(path, [e[:5] for e in episodes], sim, gamma, horizon)
    _check_actions(data.transitions, pols, index, [e[0] for e in episodes])
    if cut and notes is not None:
        notes.append(
            f"{path}: {cut} of {len(episodes)} episodes are longer than the horizon "
            f"H = {horizon} steps (γ = {gamma:g}); ABC and LSPI use their first {horizon} "
            "steps, as long as the simulated episodes they are compared with"
        )
    if horizon is not None:  # what a job compares them with (abcrl.rollout.log_horizon)
        try:
            steps = log_horizon(data.length, data.terminated, horizon)
        except ValueError as exc:
            raise DataFileError(f"{path}: {exc}") from None
        if steps < horizon and notes is not None:
            notes.append(
                f"{path}: its episodes are cut at {steps} steps, not terminal: ABC simulates "
                f"{steps}-step episodes to compare with them (planning still looks H = "
                f"{horizon} steps ahead)"
            )
    return replace(data, policies=pols, policy=index)


def _policies(path: Path, policies: object, sim: Simulator, allow: Allow) -> tuple[Policy, ...]:
    """The file's policies (version 1: the uniformly random one), each checked against ``sim``."""
    if policies is None:
        return (RandomPolicy(sim.n_actions),)
    if not isinstance(policies, list) or not 1 <= len(policies) <= MAX_POLICIES:
        raise DataFileError(f"{path}: policies must be a list of 1 … {MAX_POLICIES} policies")
    out = []
    for i, d in enumerate(policies):
        try:
            pol = policy_from_dict(d, allow)
        except ValueError as exc:
            raise DataFileError(f"{path}: policy {i}: {exc}") from None
        try:
            check_policy(pol, sim)
        except ValueError as exc:
            raise DataFileError(f"{path}: policy {i} {exc}") from None
        out.append(pol)
    values = sum(count_values(p.to_dict()) for p in out)
    if values > MAX_LOGGED_VALUES:  # what a job carries: refused here, before any work
        raise DataFileError(
            f"{path}: its policies hold {values:,} values (Q tables, weights, tree nodes); "
            f"a job carries at most {MAX_LOGGED_VALUES:,}: log fewer or smaller policies"
        )
    return tuple(out)


def _check_actions(transitions, policies, index: np.ndarray, where: list[str]) -> None:
    """DataFileError at the first step whose action its (deterministic) policy never takes.

    A log labelled with the wrong policy would otherwise be simulated under that
    policy without a word. Only a greedy policy (linear-greedy, or ε-greedy with
    ε = 0) rules actions out; a step where the logged action's value is within
    rounding of the best is a tie, not a contradiction.
    """
    for i, policy in enumerate(policies):
        greedy = _greedy_part(policy)
        if greedy is None:
            continue
        rows = np.flatnonzero(index[transitions.episode] == i)
        if not rows.size:
            continue
        q = greedy.q_values(transitions.state[rows])
        taken = q[np.arange(rows.size), transitions.action[rows]]
        best = q.max(axis=1)
        wrong = np.flatnonzero(best - taken > 1e-9 * (1.0 + np.abs(best)))
        if wrong.size:
            row = rows[wrong[0]]
            episode = int(transitions.episode[row])
            step = int(row - np.flatnonzero(transitions.episode == episode)[0])
            raise DataFileError(
                f"{where[episode]}: step {step} took action {transitions.action[row]}, which its "
                f"policy {i} ({policy.to_dict()['kind']}, deterministic) never takes there (it "
                f"takes {int(np.argmax(q[wrong[0]]))}); {wrong.size} of its {rows.size} steps "
                "disagree. "
                "Is this the policy that made it? A policy that only mostly did is epsilon-greedy"
            )


def _greedy_part(policy: Policy) -> PlannedPolicy | None:
    """The linear-, grid- or forest-greedy policy a deterministic ``policy`` is, else None."""
    if isinstance(policy, EpsilonGreedyPolicy) and policy.epsilon == 0:
        policy = policy.base
    return policy if isinstance(policy, tuple(_READS)) else None


def check_policy(policy: Policy, sim: Simulator) -> None:
    """ValueError unless ``policy`` can act in ``sim`` (its actions, its basis's states)."""
    if policy.n_actions != sim.n_actions:
        raise ValueError(f"has {policy.n_actions} actions; {sim.name} has {sim.n_actions}")
    base = getattr(policy, "base", policy)
    what = _READS.get(type(base))
    if what is not None and base.state_dim != sim.state_dim:
        raise ValueError(
            f"has {what} over {base.state_dim} state variables; {sim.name} has {sim.state_dim}"
        )


#: What each planned kind's states go through, for check_policy's line.
_READS = {LinearGreedyPolicy: "a basis", GridGreedyPolicy: "a grid", ForestGreedyPolicy: "trees"}


#: A JSON Lines episode's fields: the first four in every episode.
_EPISODE_FIELDS = ("states", "actions", "rewards", "terminal", "policy")


def _numbers(value, where: str, field: str, kinds: str, form: str) -> np.ndarray:
    """An episode's field as an array of numbers of ``kinds`` (numpy's: i u f), or one
    line naming it: numpy would take "1" and true as numbers, and say of ragged rows only
    that the shape is inhomogeneous."""
    stack = [value]
    while stack:  # JSON's true is no number here, though numpy would take it as 1
        v = stack.pop()
        if isinstance(v, list):
            stack.extend(v)
        elif isinstance(v, bool) or not isinstance(v, int | float) or (
            isinstance(v, float) and "f" not in kinds
        ):
            raise DataFileError(f"{where}: {field} must be {form}, got {v!r}")
    try:
        out = np.asarray(value)
    except (TypeError, ValueError):
        raise DataFileError(f"{where}: {field} must be {form}, with rows of one length") from None
    if out.size and out.dtype.kind not in kinds:  # e.g. an integer past 64 bits
        raise DataFileError(f"{where}: {field} must be {form}, got {out.ravel()[0]!r}")
    return out.astype(np.float64) if "f" in kinds else out


def _read_jsonl(path: Path) -> tuple[list[tuple], list | None]:
    episodes, policies = [], None
    with path.open() as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                ep = json.loads(line)
            except json.JSONDecodeError as exc:
                raise DataFileError(f"{where}: not JSON ({exc.msg})") from None
            except RecursionError:  # e.g. [[[[…]]]]: Python's parser gives up, loudly
                raise DataFileError(f"{where}: nested too deep to be an episode") from None
            if not isinstance(ep, dict):
                raise DataFileError(f"{where}: expected an object per line")
            if "abcrl_history" in ep:
                if episodes or policies is not None:
                    raise DataFileError(f"{where}: the header must be the first line")
                if ep["abcrl_history"] != VERSION:
                    raise DataFileError(
                        f"{where}: abcrl_history = {ep['abcrl_history']!r}; a header says "
                        f"version {VERSION} (version 1 files have no header line): "
                        f'{{"abcrl_history": {VERSION}, "policies": [...]}}'
                    )
                if "policies" not in ep:  # version 1 has no header at all
                    raise DataFileError(
                        f"{where}: a version {VERSION} header needs its policies: "
                        f'{{"abcrl_history": {VERSION}, "policies": [...]}}'
                    )
                policies = ep["policies"]
                continue
            if "policies" in ep and not episodes and policies is None:
                raise DataFileError(
                    f"{where}: a header needs its version too: "
                    f'{{"abcrl_history": {VERSION}, "policies": [...]}}'
                )
            if "policy" in ep and policies is None:  # it would be read as the random one's
                raise DataFileError(
                    f"{where}: policy indexes the header's policies, and this file has no "
                    f'header: add a first line {{"abcrl_history": {VERSION}, "policies": '
                    "[...]}, or drop policy (a file without a header is the random policy's)"
                )
            if unknown := sorted(set(ep) - set(_EPISODE_FIELDS)):  # a typo changes meaning
                raise DataFileError(
                    f"{where}: unknown field {unknown[0]!r}; an episode has "
                    f"{', '.join(_EPISODE_FIELDS)} (policy with a header)"
                )
            missing = [k for k in _EPISODE_FIELDS[:4] if k not in ep]
            if missing:
                raise DataFileError(f"{where}: missing field {missing[0]!r}")
            states = _numbers(ep["states"], where, "states", "iuf", "lists of numbers, one a state")
            actions = _numbers(ep["actions"], where, "actions", "iu", "a list of integers")
            rewards = _numbers(ep["rewards"], where, "rewards", "iuf", "a list of numbers")
            terminal = ep["terminal"]
            if not isinstance(terminal, bool):
                raise DataFileError(f"{where}: terminal must be true or false, got {terminal!r}")
            policy = ep.get("policy", 0)
            if isinstance(policy, bool) or not isinstance(policy, int):
                raise DataFileError(f"{where}: policy must be an index, got {policy!r}")
            episodes.append((where, states, actions, rewards, terminal, policy))
            if len(episodes) > MAX_EPISODES:
                raise DataFileError(f"{path}: more than {MAX_EPISODES} episodes")
    return episodes, policies


def _read_npz(path: Path) -> tuple[list[tuple], list | None]:
    with path.open("rb") as f:
        if f.read(4) != b"PK\x03\x04":  # np.load would try it as a pickle
            raise DataFileError(f"{path}: not an npz file (an npz is a zip archive)")
    names = ("states", "actions", "rewards", "lengths", "terminal")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in names if k not in z.files]
            if missing:
                raise DataFileError(f"{path}: missing array {missing[0]!r}")
            arrays = {k: z[k] for k in names}
            extra = {k: z[k] for k in ("version", "policies", "policy") if k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise DataFileError(f"{path}: not a readable npz file ({exc})") from None
    for name in ("states", "rewards"):  # complex numbers would lose their imaginary part
        if arrays[name].dtype.kind not in "fiu":
            raise DataFileError(f"{path}: {name} must be real numbers, got {arrays[name].dtype}")
    lengths = arrays["lengths"]
    if lengths.ndim != 1 or lengths.dtype.kind not in "iu" or np.any(lengths < 0):
        raise DataFileError(f"{path}: lengths must be a 1-D array of non-negative integers")
    n = lengths.size
    terminal = arrays["terminal"]
    if terminal.ndim == 1 and terminal.size != n:  # which of the two is short is not known
        raise DataFileError(
            f"{path}: lengths has {n} entries and terminal {terminal.size}: one each per episode"
        )
    if terminal.shape != (n,) or terminal.dtype != bool:
        raise DataFileError(f"{path}: terminal must be {n} booleans, one per episode")
    for name in ("actions", "rewards"):
        got = arrays[name].shape
        if got != (lengths.sum(),):
            raise DataFileError(
                f"{path}: {name} must be one number a step, shape (sum(lengths),) = "
                f"({lengths.sum()},), got {got}"
            )
    if arrays["states"].ndim != 2 or arrays["states"].shape[0] != lengths.sum() + n:
        raise DataFileError(
            f"{path}: states must have sum(lengths) + episodes = {lengths.sum() + n} rows"
        )
    policies, index = _npz_policies(path, extra, n)
    episodes = []
    s0 = a0 = 0
    for i, t in enumerate(lengths.tolist()):
        episodes.append(
            (
                f"{path} episode {i}",
                arrays["states"][s0 : s0 + t + 1],
                arrays["actions"][a0 : a0 + t],
                arrays["rewards"][a0 : a0 + t],
                bool(arrays["terminal"][i]),
                int(index[i]),
            )
        )
        s0, a0 = s0 + t + 1, a0 + t
    return episodes, policies


def _npz_policies(path: Path, extra: dict, n: int) -> tuple[list | None, np.ndarray]:
    """Version 2's policies and per-episode indices; version 1: none, all zero."""
    if "version" not in extra:
        if extra:  # policies or policy alone: read as version 1, they would be ignored
            raise DataFileError(
                f"{path}: array {sorted(extra)[0]!r} but no version: a version {VERSION} "
                f"file has the arrays version = {VERSION}, policies and policy"
            )
        return None, np.zeros(n, dtype=np.int64)
    if extra["version"].shape != () or int(extra["version"]) != VERSION:
        raise DataFileError(f"{path}: version {extra['version']}; this abcrl reads 1 and {VERSION}")
    if "policies" not in extra or "policy" not in extra:
        raise DataFileError(
            f"{path}: a version {VERSION} file needs the arrays policies and policy"
        )
    index = extra["policy"]
    if index.shape != (n,) or index.dtype.kind not in "iu":
        raise DataFileError(f"{path}: policy must be {n} integers, one per episode")
    try:
        policies = json.loads(str(extra["policies"]))
    except (ValueError, RecursionError):
        raise DataFileError(f"{path}: policies must be JSON text") from None
    return policies, index.astype(np.int64)


def _to_episodes(
    path: Path, episodes: list[tuple], sim: Simulator, gamma: float, horizon: int | None
) -> tuple[Episodes, int]:
    """The checked episodes, each cut at ``horizon`` steps; and how many were cut."""
    parts, utilities, lengths, terminal = [], [], [], []
    cut = 0
    d = sim.state_dim
    for e, (where, states, actions, rewards, term) in enumerate(episodes):
        t = rewards.shape[0] if rewards.ndim == 1 else -1
        if t < 1:
            raise DataFileError(f"{where}: rewards must be a non-empty list of numbers")
        if states.shape != (t + 1, d):
            raise DataFileError(
                f"{where}: states must be {t + 1} × {d} ({sim.name} has state "
                f"({', '.join(sim.state_names)})), got {states.shape}"
            )
        if actions.shape != (t,) or actions.dtype.kind not in "iu":
            raise DataFileError(f"{where}: actions must be {t} integers")
        bad = np.flatnonzero((actions < 0) | (actions >= sim.n_actions))
        if bad.size:
            raise DataFileError(
                f"{where}: action {actions[bad[0]]} at step {bad[0]}; "
                f"allowed 0 … {sim.n_actions - 1}"
            )
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(rewards))):
            raise DataFileError(f"{where}: states and rewards must be finite")
        r_min, r_max = sim.reward_range
        out = np.flatnonzero((rewards < r_min) | (rewards > r_max))
        if out.size:  # a history of another simulator, most likely
            raise DataFileError(
                f"{where}: reward {rewards[out[0]]:g} at step {out[0]} is outside "
                f"{sim.name}'s range [{r_min:g}, {r_max:g}]"
            )
        if horizon is not None and t > horizon:  # cut: its last kept transition bootstraps
            states, actions, rewards, term, t = (
                states[: horizon + 1], actions[:horizon], rewards[:horizon], False, horizon
            )  # fmt: skip
            cut += 1
        done = np.zeros(t, dtype=bool)
        done[-1] = term
        parts.append(
            Transitions(
                states[:-1],
                actions.astype(np.int64),
                rewards,
                states[1:],
                done,
                np.full(t, e, dtype=np.int64),
            )
        )
        # Discounts and sum accumulated in step order, as the simulator does.
        discounts = np.cumprod(np.r_[1.0, np.full(t - 1, gamma)])
        utilities.append(float(np.cumsum(discounts * rewards)[-1]))
        lengths.append(t)
        terminal.append(term)
    arrays = (np.array(utilities), np.array(lengths), np.array(terminal))
    return Episodes(*arrays, Transitions.concat(parts)), cut


def save_history(path: str | Path, episodes: Episodes) -> None:
    """Write recorded episodes (``record=True``) in the format the suffix names, with the
    policies that made them (``episodes.policies``: abcrl.sequential.observe sets them)."""
    path = Path(path)
    tr = episodes.transitions
    if tr is None:
        raise ValueError("save_history needs episodes simulated with record=True")
    if not episodes.policies or episodes.policy is None:
        raise ValueError("save_history needs the episodes' policies (abcrl.sequential.observe)")
    per = []
    for e in range(episodes.utility.size):
        rows = np.flatnonzero(tr.episode == e)
        states = np.vstack([tr.state[rows], tr.next_state[rows[-1:]]])
        per.append((states, tr.action[rows], tr.reward[rows], bool(episodes.terminated[e])))
    if path.suffix not in (".npz", ".jsonl"):
        raise ValueError(f"{path}: unknown suffix {path.suffix!r}; allowed: .npz, .jsonl")
    policies = [p.to_dict() for p in episodes.policies]
    with atomic_path(path) as tmp:
        _write_history(tmp, path.suffix, per, policies, episodes.policy)


def _write_history(path: Path, suffix: str, per: list, policies: list, index) -> None:
    if suffix == ".npz":
        with path.open("wb") as f:  # a file object: savez would append ".npz" to a name
            np.savez(
                f,
                states=np.vstack([p[0] for p in per]),
                actions=np.concatenate([p[1] for p in per]),
                rewards=np.concatenate([p[2] for p in per]),
                lengths=np.array([p[1].size for p in per], dtype=np.int64),
                terminal=np.array([p[3] for p in per], dtype=bool),
                version=np.array(VERSION),
                policies=np.array(json.dumps(policies)),
                policy=np.asarray(index, dtype=np.int64),
            )
        return
    with path.open("w") as f:
        f.write(json.dumps({"abcrl_history": VERSION, "policies": policies}) + "\n")
        for (states, actions, rewards, term), i in zip(per, index.tolist(), strict=True):
            record = {
                "states": states.tolist(),
                "actions": actions.tolist(),
                "rewards": rewards.tolist(),
                "terminal": term,
                "policy": i,
            }
            f.write(json.dumps(record) + "\n")
