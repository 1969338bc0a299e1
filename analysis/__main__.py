"""``python -m analysis evaluate|compare|videos|publish|report`` (the Makefile's analyze, compare,
videos, publish, report).

The only place of the analysis stage that reads argv. Exit status: 0 done; 1 some run could
not be analysed (named; the others were), the SLURM analysis job failed, or an OS error (one
line); 2 a user's mistake (one message, nothing written); 130 Ctrl-C (one line: what was
evaluated, what still waits). Any other exception is a bug and keeps its traceback (status 1).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

EXIT_FAILED = 1  # some run could not be analysed, an analysis job failed, or an OS error
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # Ctrl-C, as a shell reports SIGINT
# Upper bounds of the protocol: beyond them an evaluation only allocates until the machine
# runs out of memory (every episode's actions are kept, up to the step cap each)
MAX_EPISODES = 100_000
MAX_EPISODE_STEPS = 1_000_000


class UsageError(Exception):
    pass


def _protocol(args: argparse.Namespace):
    from analysis.protocol import Protocol

    episodes = _count(args.episodes, "EPISODES", MAX_EPISODES)
    max_steps = _count(args.max_episode_steps, "MAX_EPISODE_STEPS", MAX_EPISODE_STEPS)
    return Protocol(episodes=episodes, max_episode_steps=max_steps)


def _count(text: object, name: str, most: int) -> int:
    """A positive integer in plain ASCII digits, at most ``most``."""
    from dqn_core.spec import shown

    raw = str(text)
    if not (raw.isascii() and raw.isdigit()) or len(raw) > len(str(most)) or not 1 <= int(raw) <= most:
        raise UsageError(f"{name}={shown(raw)}: expected positive integers, from 1 to {most}")
    return int(raw)


def _seed(args: argparse.Namespace) -> int | None:
    """``SEED``, read as ``make submit`` reads it (``jobs.inputs.parse_seed``)."""
    from jobs.catalogue import SpecError
    from jobs.inputs import parse_seed

    if args.seed in (None, ""):
        return None
    try:
        return parse_seed(str(args.seed))
    except SpecError as e:
        raise UsageError(str(e)) from None


def _folder(text: str, name: str, example: str, writable: bool = False) -> Path:
    """``RUNS``, ``RESULTS`` or ``PUBLISHED``, checked as ``make submit`` checks ``RUNS``
    (``jobs.inputs.runs_root_of``: not a file, no dangling symlink, and where ``writable``
    a folder can be made there, tried and undone), before any evaluation is spent."""
    from jobs.catalogue import SpecError
    from jobs.inputs import runs_root_of

    try:
        return runs_root_of(text, writable, name, example)
    except SpecError as e:
        raise UsageError(str(e)) from None


def _exp(args: argparse.Namespace) -> str:
    """``EXP``: an experiment name (what jobs/experiments/ and RUNS hold), never a path or pattern."""
    import re

    from jobs.spec import NAME_MAX_CHARS, NAME_PATTERN

    exp = args.exp or ""
    if not exp or not re.fullmatch(NAME_PATTERN, exp) or len(exp) > NAME_MAX_CHARS:
        raise UsageError(
            f"EXP={exp!r}: expected an experiment name (lower-case letters, digits, '.', '_', '-'); "
            f"runs there: {_known(Path(args.runs))}"
        )
    return exp


def _known(runs: Path) -> str:
    from dqn_core.run_folder import find_runs

    names = sorted({run.experiment for run in find_runs(runs)})
    return ", ".join(names) or "none"


def _verified(run, steps: list[int]):
    """The checkpoints of ``run`` at ``steps`` that verify, in that order."""
    from dqn_core import checkpoint as ck

    for step in steps:
        try:
            yield ck.verify(run.checkpoint_dir(step))
        except ck.CheckpointError:
            continue


def cmd_evaluate(args: argparse.Namespace) -> int:
    import pyarrow.compute as pc

    from analysis import plots, science, tables
    from analysis.analyze import UnreadableSpec, analyze, runs_of, spec_of
    from dqn_core import checkpoint as ck
    from jobs.spec import CLUSTERS

    protocol = _protocol(args)
    seed = _seed(args)
    args.exp = _exp(args)
    runs_root = _folder(args.runs, "RUNS", "runs")
    results = _folder(args.results, "RESULTS", "results", writable=True)
    if not runs_of(runs_root, args.exp, seed):
        raise UsageError(
            f"no runs of EXP={args.exp!r}{'' if seed is None else f' SEED={seed}'} under {runs_root}; "
            f"runs there: {_known(runs_root)}"
        )
    if args.cluster not in CLUSTERS:
        raise UsageError(f"CLUSTER={args.cluster!r} is not one of {', '.join(CLUSTERS)}")
    if args.cluster == "slurm":
        from dqn_core.run_folder import experiment_logs
        from jobs.submit import submit_command

        # this same evaluation, run in place on a node, with the first readable run's resources
        spec = _first_spec(runs_of(runs_root, args.exp, seed))
        command = [sys.executable, "-m", "analysis", "evaluate", "--exp", args.exp, "--runs", str(runs_root)]
        command += ["--results", str(results), "--episodes", str(protocol.episodes)]
        command += ["--max-episode-steps", str(protocol.max_episode_steps), "--cluster", "debug"]
        if seed is not None:
            command += ["--seed", str(seed)]
        log_dir = experiment_logs(runs_root, args.exp, "analysis")
        try:
            job_id, log_path = submit_command(command, spec, log_dir, f"analyze-{args.exp}", args.wait)
        except RuntimeError as e:  # submitit's FailedJobError (sbatch refused) or a failed job
            why = " ".join(str(e).split())[:400]
            if "failed during processing" in str(e) or type(e).__name__ == "UncompletedJobError":
                print(f"error: the analysis job failed: {why}", file=sys.stderr)
                return EXIT_FAILED
            raise UsageError(f"the analysis job did not run: {why}") from None
        print(f"submitted analysis job {job_id}; log: {log_path}")
        return 0
    report = analyze(runs_root, results, args.exp, seed, protocol)
    summary = tables.read(results, "summary", protocol.protocol_id)
    mine = summary.filter(pc.equal(summary["experiment"], args.exp)) if summary.num_rows else summary
    try:
        science.refuse_mixed(mine, [args.exp], results)
    except science.MixedScience as e:  # the rows are written; only the pooled curves are refused
        print(f"warning: no learning curves written: {e}", file=sys.stderr)
        mine = mine.slice(0, 0)
    if mine.num_rows:
        plots.learning_curves(mine, args.exp, results / "plots")
        for run in runs_of(runs_root, args.exp, seed):  # Q-values: the newest evaluated one's best episode
            try:
                spec = spec_of(run)
            except UnreadableSpec:  # in report.bad_runs already
                continue
            if spec.env.observation == "cartpole":
                continue
            pairs = zip(mine["checkpoint_step"].to_pylist(), mine["seed"].to_pylist(), strict=True)
            evaluated = {step for step, s in pairs if s == spec.seed}  # another seed's row: none of it
            newest = next((c for c in _verified(run, sorted(evaluated, reverse=True))), None)
            if newest is not None:
                from analysis.videos import q_values_for_checkpoint

                q_values_for_checkpoint(results, spec, newest.step, protocol, ck.load_torch(newest, "model"))
    print(
        f"{args.exp}: evaluated {report.evaluated} checkpoints ({report.episodes} episodes), "
        f"{report.skipped_done} already done, {report.skipped_bad} failed verification; tables under "
        f"{results}/episodes and {results}/summary, plots under {results}/plots"
    )
    return _bad_runs(report.bad_runs)


def _first_spec(runs: list):
    """The spec of the first run whose spec.json reads (a SLURM analysis job's resources)."""
    from analysis.analyze import UnreadableSpec, spec_of

    errors = []
    for run in runs:
        try:
            return spec_of(run)
        except UnreadableSpec as e:
            errors.append(str(e))
    raise UsageError(f"no run has a readable spec.json: {'; '.join(errors)[:600]}")


def _bad_runs(bad: list[str]) -> int:
    """Name every run that could not be analysed (the others were): exit status 1 if any."""
    for why in bad:
        print(f"error: not analysed: {why}", file=sys.stderr)
    return EXIT_FAILED if bad else 0


def cmd_follow(args: argparse.Namespace) -> int:
    """One run's pending checkpoints, as training commits them (started by the job layer)."""
    from analysis.follow import follow, machine_cores

    protocol = _protocol(args)
    seed = _seed(args)
    args.exp = _exp(args)
    if seed is None:
        raise UsageError("SEED is required: the evaluation that follows training is of one run")
    slots = machine_cores() if args.machine_slots else 0  # one per core the machine gives
    report = follow(Path(args.runs), Path(args.results), args.exp, seed, protocol, slots)
    if report is None:
        print(f"{args.exp} seed {seed}: another evaluation follows this run; nothing to do here")
        return 0
    print(
        f"{args.exp} seed {seed}: evaluated {report.evaluated} checkpoints ({report.episodes} episodes), "
        f"{report.skipped_bad} failed verification; tables under {args.results}"
    )
    for folder, why in sorted(report.unevaluable.items()):  # each one once, over every pass
        done = report.set_aside.get(folder.name)
        print(f"  {folder.name}: not evaluated: {why}" + (f"; {done}" if done else ""))
    return 0


def _protocols_there(results: Path, experiments: list[str], asked: str = "") -> str:
    """``; evaluated there under EPISODES=2 MAX_EPISODE_STEPS=1000``: the protocols the
    experiments' rows do have (the evaluation that follows training may use others), other
    than ``asked`` (naming the one asked as another would read as a mismatch)."""
    import json as _json

    import pyarrow.parquet as pq

    found = set()
    for exp in experiments:
        for path in sorted((results / "summary" / f"experiment={exp}").glob("seed=*/ckpt-*.parquet"))[:50]:
            try:
                meta = _json.loads((pq.read_schema(path).metadata or {})[b"protocol"])
                found.add(f"EPISODES={meta['episodes']} MAX_EPISODE_STEPS={meta['max_episode_steps']}")
            except (OSError, ValueError, KeyError, TypeError):
                continue
    found.discard(asked)
    return f"; evaluated there under {' or '.join(sorted(found))}" if found else ""


def _stat(args: argparse.Namespace) -> str:
    """``STAT``: which statistic over seeds the tables show first."""
    from analysis.compare import STATS

    if args.stat not in STATS:
        raise UsageError(f"STAT={args.stat!r}: choose one of {', '.join(STATS)}")
    return args.stat


def _pairs(text: str, experiments: list[str] | None) -> list[tuple[str, str]] | None:
    """``PAIRS``: ``"x:y z:w"``, the ordered pairs (P(x > y)) the improvement table lists; None
    when empty (then the default: one sweep's cells one key apart). Each of ``experiments``
    (None: not checked here)."""
    from dqn_core.spec import shown

    if not text.strip():
        return None
    pairs = []
    for item in text.split():
        x, sep, y = item.partition(":")
        if not sep or not x or not y or ":" in y or x == y:
            raise UsageError(
                f"PAIRS={shown(text)}: {shown(item)} is not a pair of two experiments, X:Y "
                "(P(X > Y)), e.g. PAIRS='a.lr2.5e-4:a.lr1e-3 b:c'"
            )
        unknown = [e for e in (x, y) if experiments is not None and e not in experiments]
        if unknown:
            raise UsageError(
                f"PAIRS={shown(text)}: {', '.join(map(shown, unknown))} is not among the experiments "
                f"compared ({', '.join(experiments or [])})"
            )
        if (x, y) not in pairs:
            pairs.append((x, y))
    return pairs


def cmd_compare(args: argparse.Namespace) -> int:
    from analysis import plots, tables
    from analysis.compare import BUDGETS, PairsAcrossGames, compare, raw_groups

    experiments = list(dict.fromkeys(args.exps.split()))  # one named twice is one experiment
    if not experiments:
        raise UsageError('EXPS is required, e.g. EXPS="ram-50k-buffer image-50k-buffer"')
    if args.by not in ("", *BUDGETS):
        raise UsageError(f"BY={args.by!r}: choose one of {', '.join(BUDGETS)}")
    _stat(args)
    profile_at = _budget(args.profile_at)
    pairs = _pairs(args.pairs, experiments)
    protocol = _protocol(args)
    _folder(args.results, "RESULTS", "results", writable=True)
    args.by = _by(args.by, Path(args.results), experiments, protocol.protocol_id)
    try:
        options = {"stat": args.stat, "profile_at": profile_at, "pairs": pairs}
        print(compare(Path(args.results), experiments, args.by, protocol.protocol_id, **options))
    except LookupError as e:
        asked = f"EPISODES={protocol.episodes} MAX_EPISODE_STEPS={protocol.max_episode_steps}"
        there = _protocols_there(Path(args.results), experiments, asked)
        raise UsageError(f"{e} (under {asked}{there})") from None
    except PairsAcrossGames as e:
        raise UsageError(str(e)) from None
    summary = tables.read(Path(args.results), "summary", protocol.protocol_id)
    for group in raw_groups(summary, experiments):  # a game's own: raw points of two share no axis
        plots.comparison_curves(summary, group, args.by, Path(args.results) / "plots")
    print(f"\nwritten under {args.results}/compare and {args.results}/plots")
    return 0


def _by(by: str, results: Path, experiments: list[str], protocol_id: str) -> str:
    """BY, or where it is not given the paper's training lives for experiments of one game and
    agent steps for several: a life means another thing in each game, and in one without lives
    (pong, freeway) a "life" is a whole game, so lives budgets do not line up across games."""
    from analysis import across_games, tables

    try:
        games = set(
            across_games.game_of_experiments(
                tables.read(results, "summary", protocol_id), experiments
            ).values()
        )
    except ValueError:  # an experiment of two games: compare says so
        games = set()
    if len(games) <= 1:
        return by or "lives"
    if by == "lives":
        print(
            f"warning: BY=lives across {len(games)} games ({', '.join(sorted(games))}): a training life is "
            "another thing in each game (a whole game where it has no lives); BY=steps lines them up",
            file=sys.stderr,
        )
    return by or "steps"


def _budget(text: str | None) -> float | None:
    """``PROFILE_AT``: empty (the largest budget every experiment reached) or a positive number."""
    import math

    if text in (None, ""):
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not math.isfinite(value) or value <= 0:
        raise UsageError(f"PROFILE_AT={text!r}: expected a positive number of BY units (steps, lives, hours)")
    return value


def cmd_videos(args: argparse.Namespace) -> int:
    from analysis import tables
    from analysis.analyze import UnreadableSpec, runs_of, spec_of
    from analysis.videos import videos_for_checkpoint

    protocol = _protocol(args)
    seed = _seed(args)
    args.exp = _exp(args)
    runs_root = _folder(args.runs, "RUNS", "runs")
    results = _folder(args.results, "RESULTS", "results", writable=True)
    runs = runs_of(runs_root, args.exp, seed)
    if not runs:
        raise UsageError(f"no runs of EXP={args.exp!r} under {runs_root}; runs there: {_known(runs_root)}")
    bad: list[str] = []
    todo = []  # (spec, its evaluated steps), every check made before any video is written
    for run in runs:
        try:
            spec = spec_of(run)
        except UnreadableSpec as e:  # the other runs' videos are made; this one is named
            bad.append(str(e))
            continue
        if spec.env.observation == "cartpole":
            raise UsageError(f"EXP={args.exp}: CartPole has no screen to record; videos are of Atari games")
        part = tables.partition_dir(results, "episodes", spec.name, spec.seed)
        steps = sorted(int(p.name.split("-")[1]) for p in part.glob(f"ckpt-*-{protocol.protocol_id}.parquet"))
        todo.append((spec, steps))
    unevaluated = [spec.seed for spec, steps in todo if not steps]
    if todo and len(unevaluated) == len(todo):
        raise UsageError(f"{args.exp}: nothing evaluated under this protocol; run make analyze first")
    count = 0
    for spec, steps in todo:
        for step in steps:
            for path in videos_for_checkpoint(results, spec, step, protocol):
                print(path)
                count += 1
    print(f"{count} videos under {results}/videos")
    if unevaluated:  # a queued or just-started seed: the others' videos are made
        seeds = ", ".join(map(str, unevaluated))
        print(f"note: {args.exp} seed {seeds}: nothing evaluated under this protocol yet, so no videos")
    return _bad_runs(bad)


def _partial(text: str) -> bool:
    """``PARTIAL``: 1 publishes runs not finished or not fully evaluated, labelled partial."""
    from dqn_core.spec import shown

    value = text.strip().lower()
    if value in ("", "0", "no", "false"):
        return False
    if value in ("1", "yes", "true"):
        return True
    raise UsageError(f"PARTIAL={shown(text)}: expected 1 (publish unfinished runs, labelled partial) or 0")


def _names(variable: str, text: str) -> list[str]:
    """``KEEP`` / ``DROP``: experiments of the earlier publication at PUBLISHED, or ``all``."""
    import re

    from dqn_core.spec import shown
    from jobs.spec import NAME_MAX_CHARS, NAME_PATTERN

    names = text.split()
    if "all" in names and len(names) > 1:
        raise UsageError(f"{variable}={shown(text)}: 'all' or experiment names, not both")
    for name in names:
        if not re.fullmatch(NAME_PATTERN, name) or len(name) > NAME_MAX_CHARS:
            raise UsageError(
                f"{variable}={shown(text)}: {shown(name)} is not an experiment name (lower-case letters, "
                "digits, '.', '_', '-'); expected 'all' or the names of experiments in the publication"
            )
    return names


def cmd_publish(args: argparse.Namespace) -> int:
    from analysis.publish import publish

    experiments = list(dict.fromkeys(args.exps.split()))  # a name given twice is published once
    if not experiments:
        raise UsageError('EXPS is required, e.g. EXPS="image-50k-buffer ram-50k-buffer"')
    for exp in experiments:
        _exp(argparse.Namespace(exp=exp, runs=args.runs))
    partial, keep, drop = _partial(args.partial), _names("KEEP", args.keep), _names("DROP", args.drop)
    pairs = _pairs(args.pairs, None)  # checked against EXPS and what is kept, by publish
    if not args.out:
        raise UsageError("PUBLISHED is empty: name the folder to publish into (default results/published)")
    _folder(args.runs, "RUNS", "runs")
    _folder(args.results, "RESULTS", "results")
    out = _folder(args.out, "PUBLISHED", "results/published", writable=True)
    if out.resolve() == Path(args.results).resolve():
        raise UsageError(f"PUBLISHED={args.out!r} must differ from RESULTS")
    try:
        stat = _stat(args)
        done = publish(
            Path(args.runs), Path(args.results), experiments, out, _protocol(args), stat=stat,
            partial=partial, keep=keep, drop=drop, pairs=pairs,
        )  # fmt: skip
    except LookupError as e:
        raise UsageError(str(e)) from None
    for note in done.notes:
        print(f"note: {note}")
    print(f"published {len(done.files)} files under {out}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """RESULTS/report/index.html: one static page of RESULTS (and of RUNS' run folders, when
    given; a publication's own runs/ when RUNS is empty)."""
    from analysis.report import PUBLICATION_MARKER, write_report

    results = _folder(args.results, "RESULTS", "results", writable=True)
    runs: Path | None = None
    if args.runs:
        runs = _folder(args.runs, "RUNS", "runs")
        if not runs.is_dir():
            raise UsageError(f"RUNS={args.runs!r} does not exist: name the run folders, or RUNS= for none")
    elif (results / PUBLICATION_MARKER).is_file() and (results / "runs").is_dir():
        runs = results / "runs"  # a publication's exported weights
    _refresh_compare(results, args)
    try:
        page = write_report(
            results, runs, args.exps.split(), not_evaluated=getattr(args, "not_evaluated", None)
        )
    except LookupError as e:
        raise UsageError(str(e)) from None
    print(f"report: {page} (open it in a browser; no server needed)")
    return 0


def _refresh_compare(results: Path, args: argparse.Namespace) -> None:
    """The compare tables of exactly the report's experiments, built anew from the summary
    (tables left by an earlier `make compare` of other experiments would be stale here); a
    refusal (mixed science) is a warning and the page says what it has."""
    from analysis import tables
    from analysis.compare import BUDGETS, PairsAcrossGames, compare

    protocol = _protocol(args)
    summary = tables.read(results, "summary", protocol.protocol_id)
    every = tables.read(results, "summary")  # under any protocol: what a refresh may leave out
    known = sorted(set(every["experiment"].to_pylist())) if every.num_rows else []
    present = set(summary["experiment"].to_pylist()) if summary.num_rows else set()
    wanted = list(dict.fromkeys(args.exps.split())) or known
    experiments = [e for e in wanted if e in present]
    others = [e for e in wanted if e in known and e not in present]
    if others:  # evaluated under another protocol: not compared under this one, and said so
        asked = f"EPISODES={protocol.episodes} MAX_EPISODE_STEPS={protocol.max_episode_steps}"
        print(
            f"warning: {', '.join(others)} {'has' if len(others) == 1 else 'have'} no rows under {asked}, "
            f"so the compare tables leave {'it' if len(others) == 1 else 'them'} out"
            f"{_protocols_there(results, others)}: give EPISODES= and MAX_EPISODE_STEPS=",
            file=sys.stderr,
        )
    if not experiments:
        return
    pairs = _pairs(args.pairs, experiments) if args.pairs.strip() else _published_pairs(results, experiments)
    try:
        for by in BUDGETS:
            compare(results, experiments, by, protocol.protocol_id, stat=_stat(args), pairs=pairs)
    except (LookupError, PairsAcrossGames) as e:
        print(f"warning: the compare tables were not rebuilt: {e}", file=sys.stderr)


def _published_pairs(results: Path, experiments: list[str]) -> list[tuple[str, str]] | None:
    """The PAIRS a publication at ``results`` was made with (its mark), of ``experiments``;
    None where it is no publication or was made without PAIRS (the default pairs)."""
    import json as _json

    from analysis.report import PUBLICATION_MARKER

    try:
        listed = _json.loads((results / PUBLICATION_MARKER).read_text()).get("pairs")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(listed, list):
        return None
    pairs = [tuple(p) for p in listed if isinstance(p, list) and len(p) == 2]
    return [(x, y) for x, y in pairs if x in experiments and y in experiments]


def _for_sweep(args: argparse.Namespace) -> int:
    """``SWEEP=<name>``: the command over every variant of that sweep (EXP or EXPS must then be
    empty), as its grid (``RUNS/<sweep>/sweep.json``) names them; the exit status is the worst
    of them, and 1 when a cell the grid names, or the grid itself, cannot be read (each named
    on stderr, after the command has done every cell it could)."""
    from dqn_core.run_folder import find_runs, read_sweeps

    if not args.runs:
        raise UsageError(f"SWEEP={args.sweep!r} needs RUNS: the run folders say which variants a sweep has")
    sweeps = read_sweeps(args.runs)
    found = sweeps.get(args.sweep)
    if found is None:
        known = ", ".join(sorted(sweeps)) or "none"
        raise UsageError(f"SWEEP={args.sweep!r}: no sweep of that name under {args.runs}; sweeps: {known}")
    if getattr(args, "exp", "") or getattr(args, "exps", ""):
        raise UsageError("give SWEEP or EXP/EXPS, not both")
    cells = [c for c in found.cells if find_runs(args.runs, c)]  # one without runs: a problem, named
    if cells and args.fn in (cmd_compare, cmd_report):  # of a sweep in training: what is evaluated
        done = _evaluated_cells(found.name, cells, Path(args.results))
        args.not_evaluated, cells = [c for c in cells if c not in done], done
    status = 0
    if cells and hasattr(args, "exps"):
        args.exps = " ".join(cells)
        status = args.fn(args)
    elif cells:
        statuses = []
        for i, cell in enumerate(cells):
            try:
                statuses.append(args.fn(argparse.Namespace(**{**vars(args), "exp": cell})))
            except KeyboardInterrupt as e:  # say which cells this command never reached
                rest = f"; cells not reached: {', '.join(cells[i + 1 :])}" if cells[i + 1 :] else ""
                raise KeyboardInterrupt(f"{e.args[0] if e.args else f'interrupted: {cell}'}{rest}") from None
        status = max(statuses)
    for problem in found.problems:
        print(f"error: sweep {found.name}: {problem}", file=sys.stderr)
    return max(status, EXIT_FAILED if found.problems else 0)


def _evaluated_cells(sweep: str, cells: list[str], results: Path) -> list[str]:
    """The cells of ``sweep`` with evaluated checkpoints in ``results``: a sweep in training has
    cells queued or not evaluated yet, left out of its compare and page and named (a compare of
    the cells evaluated so far is what a user asks for mid-sweep, not an error). None evaluated:
    a usage error."""
    from analysis import tables

    def evaluated(cell: str) -> bool:
        return any(tables.partition_dir(results, "summary", cell, 0).parent.glob("seed=*/*.parquet"))

    done = [c for c in cells if evaluated(c)]
    waiting = [c for c in cells if c not in done]
    if not done:
        raise UsageError(
            f"SWEEP={sweep}: none of its cells has an evaluated checkpoint in {results}/summary yet "
            f"(make analyze SWEEP={sweep})"
        )
    if waiting:
        print(
            f"note: sweep {sweep}: {', '.join(waiting)} not evaluated yet (nothing in {results}/summary): "
            "left out",
            file=sys.stderr,
        )
    return done


def _protocol_args(p: argparse.ArgumentParser) -> None:
    """EPISODES and MAX_EPISODE_STEPS, defaulting to the protocol's own (100 games, 27,000 steps)."""
    from analysis.protocol import Protocol

    p.add_argument("--episodes", default=str(Protocol.episodes))
    p.add_argument("--max-episode-steps", default=str(Protocol.max_episode_steps))


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="python -m analysis", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, fn in (("evaluate", cmd_evaluate), ("videos", cmd_videos), ("follow", cmd_follow)):
        p = sub.add_parser(name)
        p.add_argument("--exp", default="")
        p.add_argument("--seed", default=None)
        p.add_argument("--runs", default="runs")
        p.add_argument("--results", default="results")
        _protocol_args(p)
        p.add_argument("--cluster", default="auto")
        p.add_argument("--wait", action="store_true")
        if name == "follow":
            p.add_argument(
                "--machine-slots", action="store_true", help="share the machine's slots (a core each)"
            )
        p.set_defaults(fn=fn)
    p = sub.add_parser("compare")
    p.add_argument("--exps", default="")
    p.add_argument("--runs", default="runs", help="where a SWEEP's variants are found")
    p.add_argument("--by", default="")
    p.add_argument("--stat", default="iqm")
    p.add_argument("--profile-at", default="")
    p.add_argument("--pairs", default="", help="'x:y ...': the pairs of the improvement table")
    p.add_argument("--results", default="results")
    _protocol_args(p)
    p.set_defaults(fn=cmd_compare)
    p = sub.add_parser("publish")
    p.add_argument("--exps", default="")
    p.add_argument("--runs", default="runs")
    p.add_argument("--results", default="results")
    p.add_argument("--out", default="results/published")
    p.add_argument("--stat", default="iqm")
    p.add_argument("--partial", default="", help="1: publish runs not finished, labelled partial")
    p.add_argument("--keep", default="", help="experiments of the earlier publication to keep, or all")
    p.add_argument("--drop", default="", help="experiments of the earlier publication to delete, or all")
    p.add_argument("--pairs", default="", help="'x:y ...': the pairs of the improvement table")
    _protocol_args(p)
    p.set_defaults(fn=cmd_publish)
    p = sub.add_parser("report")
    p.add_argument("--exps", default="", help="empty: every experiment in RESULTS/summary")
    p.add_argument("--runs", default="", help="run folders for the status of each run; empty: none")
    p.add_argument("--stat", default="iqm")
    p.add_argument("--pairs", default="", help="'x:y ...': the pairs of the improvement table")
    _protocol_args(p)
    p.add_argument("--results", default="results")
    p.set_defaults(fn=cmd_report)
    for q in sub.choices.values():
        if q.prog.split()[-1] != "follow":
            q.add_argument("--sweep", default="", help="a sweep's name: every variant of it")
    args = parser.parse_args(argv)
    try:
        return _for_sweep(args) if getattr(args, "sweep", "") else args.fn(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:  # the machine's, not the code's: a full disk, a permission, a lost mount
        print(f"error: {type(e).__name__}: {' '.join(str(e).split())[:400]}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt as e:  # Ctrl-C: what was done and what waits, not a traceback
        print(e.args[0] if e.args else "interrupted (Ctrl-C)", file=sys.stderr)
        return EXIT_INTERRUPTED
    # any other exception is a bug: its traceback goes to stderr (the job's log), status 1


if __name__ == "__main__":
    sys.exit(main())
