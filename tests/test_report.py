"""The report page (analysis/report.py) opened in a real browser: Debian's chromium, driven by
playwright's Python API with that executable (playwright downloads no browser here).

Skipped only where chromium or playwright is missing and CI is not set; under CI it fails.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from analysis import plots, report, tables
from analysis.__main__ import main
from analysis.analyze import summary_table
from analysis.compare import BUDGETS, compare
from analysis.protocol import Protocol
from dqn_core.run_folder import RunFolder
from jobs.status import run_status
from tests.conftest import small_spec
from tests.helpers import ROOT, user_shell_env

PROTOCOL = Protocol(episodes=8, max_episode_steps=3_000)
EXPS = ["exp-a", "exp-b.lr1e-3"]  # exp-b.lr1e-3: a sweep's variant (its run folder says so)
SWEEP = "exp-b.lr"
TITLE = 'Results <b>&</b> "quoted"'


def _chromium() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return None
    return shutil.which("chromium")


@pytest.fixture(scope="module")
def browser():
    executable = _chromium()
    if executable is None:
        why = "chromium (apt-get install chromium) or playwright (pip install playwright) is missing"
        if os.environ.get("CI"):
            pytest.fail(f"{why}, and CI is set: the report's browser test must run")
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # file:// pages are opaque origins: the flag lets a canvas read the video's pixels back
        b = p.chromium.launch(
            executable_path=executable,
            args=["--no-sandbox", "--allow-file-access-from-files"],
            timeout=120_000,
        )
        yield b
        b.close()


def _frames(n: int = 30):
    """Breakout-sized RGB screens: a dark field, a bright paddle moving across (never blank)."""
    for t in range(n):
        frame = np.full((210, 160, 3), 40, np.uint8)
        frame[180:186, 10 + 4 * t : 40 + 4 * t] = (200, 72, 72)
        frame[20:30, :] = (66, 72, 200)
        yield frame


def _video(path: Path, reward: float, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An H.264 MP4 through the project's own writer (analysis.videos.render_episode), its
    replay fed synthetic frames."""
    import analysis.videos as videos

    def fake_replay(spec, protocol, episode_seed, actions, on_frame=None, **_):
        for frame in _frames():
            on_frame(frame)
        return reward

    monkeypatch.setattr(videos, "replay_episode", fake_replay)
    row = {"actions": b"", "episode_seed": 0, "reward": reward, "episode": 3}
    return videos.render_episode(small_spec("smoke-ram"), PROTOCOL, row, path)


def _results(root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Summary rows (the project's summary_table) of two experiments, two seeds, three
    checkpoints each; compare tables by every budget; real PNG plots; two MP4s."""
    rng = np.random.default_rng(0)
    for e, exp in enumerate(EXPS):
        for seed in (0, 1):
            for k, step in enumerate((1000, 2000, 3000)):
                keys = {
                    "checkpoint_step": step,
                    "checkpoint_frames": 4 * step,
                    "training_lives": 5 * (k + 1) + seed,
                    "train_wall_s": 600.0 * (k + 1),
                    "checkpoint_sha256": f"{e}{seed}{k}" * 16,
                    "protocol_id": PROTOCOL.protocol_id,
                    "spec_digest": f"digest-{exp}",
                    "game": "breakout",
                }
                rewards = rng.integers(0, 10 + 5 * k + 3 * e, PROTOCOL.episodes).astype(float)
                episodes = pa.table({"reward": rewards, "truncated": np.zeros(PROTOCOL.episodes, bool)})
                path = tables.partition_dir(root, "summary", exp, seed) / tables.file_name(
                    step, PROTOCOL.protocol_id
                )
                tables.write_once(summary_table(keys, episodes, PROTOCOL, {"agent": {"exp": exp}}), path)
    for by in BUDGETS:
        compare(root, EXPS, by, PROTOCOL.protocol_id)
    summary = tables.read(root, "summary", PROTOCOL.protocol_id)
    for exp in EXPS:
        plots.learning_curves(summary, exp, root / "plots")
    plots.comparison_curves(summary, EXPS, "steps", root / "plots")
    q = np.cumsum(rng.normal(size=(50, 4)), axis=0)
    plots.q_values_plot(
        q,
        ["NOOP", "FIRE", "RIGHT", "LEFT"],
        "q",
        root / "plots" / "q-values-exp-a-seed-0-step-0000003000.png",
    )
    # publish's layout for exp-a, make videos' layout for the variant
    _video(root / "videos" / "best-exp-a-seed-0-step-0000003000-reward-12.mp4", 12.0, monkeypatch)
    _video(
        root / "videos" / EXPS[1] / "seed-1" / "step-0000003000-best-episode-3-reward-9.mp4", 9.0, monkeypatch
    )


def _runs(root: Path) -> None:
    """exp-a seed 0: weights as make publish exports them (spec.json only); the variant's seed
    0: a submitted run (job.json of a process long gone) with its sweep's variant.json."""
    spec = small_spec("smoke-ram")
    a = RunFolder.of(root, "exp-a", 0)
    a.root.mkdir(parents=True)
    a.spec_path.write_text(spec.model_copy(update={"name": "exp-a", "seed": 0}).model_dump_json())
    b = RunFolder.of(root, EXPS[1], 0)
    b.root.mkdir(parents=True)
    b.spec_path.write_text(spec.model_copy(update={"name": EXPS[1], "seed": 0}).model_dump_json())
    b.variant_path.write_text(f'{{"experiment": "exp-b", "variant": "{EXPS[1]}", "sweep": "{SWEEP}"}}')
    b.job_path.write_text('{"cluster": "local", "job_id": "999999999", "pid": 999999999}')


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("report")
    results, runs = root / "results", root / "runs"
    with pytest.MonkeyPatch.context() as mp:
        _results(results, mp)
    _runs(runs)
    report.write_report(results, runs, [], title=TITLE)
    return results, runs


CELLS_JS = """() => Array.from(document.querySelectorAll('[data-value]')).map(e => ({
    table: e.closest('[data-table]') ? e.closest('[data-table]').dataset.table : null,
    row: e.closest('[data-row]') ? Number(e.closest('[data-row]').dataset.row) : null,
    column: e.dataset.column, value: e.dataset.value, isNull: e.dataset.null === 'true',
    tag: e.tagName, text: e.textContent}))"""

MEDIA_JS = """() => ({
  images: Array.from(document.images).map(i => ({src: i.getAttribute('src'), complete: i.complete,
                                                 width: i.naturalWidth})),
  videos: Array.from(document.querySelectorAll('video')).map(v => {
    const out = {src: v.getAttribute('src'), ready: v.readyState, duration: v.duration,
                 error: v.error ? v.error.code : null, width: v.videoWidth, lit: 0, canvas: null,
                 controls: v.controls, muted: v.muted, preload: v.getAttribute('preload')};
    try {
      const c = document.createElement('canvas');
      c.width = v.videoWidth; c.height = v.videoHeight;
      const g = c.getContext('2d');
      g.drawImage(v, 0, 0);
      const d = g.getImageData(0, 0, c.width, c.height).data;
      for (let i = 0; i < d.length; i += 4) if (d[i] + d[i + 1] + d[i + 2] > 60) out.lit++;
    } catch (e) { out.canvas = String(e); }
    return out;
  })})"""


def check_page(browser, page_path: Path) -> tuple[list[str], list[dict], dict]:
    """Open the page from disk: (what is wrong with it, its data-value cells, its media)."""
    problems: list[str] = []
    page = browser.new_page()
    try:
        page.on("console", lambda m: m.type == "error" and problems.append(f"console error: {m.text}"))
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))

        def failed(request) -> None:
            # chromium aborts a media request once it has read what it needs: no error
            if request.resource_type == "media" and request.failure == "net::ERR_ABORTED":
                return
            problems.append(f"request failed: {request.url}: {request.failure}")

        page.on("requestfailed", failed)
        page.goto(page_path.resolve().as_uri(), wait_until="load", timeout=60_000)
        try:
            page.wait_for_function(
                "() => Array.from(document.querySelectorAll('video'))"
                ".every(v => v.readyState >= 2 || v.error)",
                timeout=30_000,
            )
        except Exception as e:  # the checks below name the video that did not load
            problems.append(f"videos did not load: {type(e).__name__}")
        media = page.evaluate(MEDIA_JS)
        cells = page.evaluate(CELLS_JS)
        media["title"] = page.title()
        media["h1"] = page.eval_on_selector("h1", "e => [e.textContent, e.children.length]")
        media["states"] = page.eval_on_selector_all(
            "table[data-table^='status-']",
            "ts => ts.map(t => [t.dataset.table, Array.from(t.querySelectorAll('td[data-column=state]'))"
            ".map(td => td.textContent)])",
        )
        media["groups"] = page.eval_on_selector_all("section.group > h2", "hs => hs.map(h => h.textContent)")
    finally:
        page.close()
    for img in media["images"]:
        if not (img["complete"] and img["width"] > 0):
            problems.append(f"image not shown: {img['src']}")
    for v in media["videos"]:
        if v["error"] is not None or v["ready"] < 2 or not v["duration"] > 0:
            problems.append(f"video does not play: {v['src']} (readyState {v['ready']}, error {v['error']})")
        elif v["canvas"] is not None or v["lit"] == 0:
            problems.append(f"video's first frame is blank or unreadable: {v['src']} ({v['canvas']})")
    return problems, cells, media


def assert_numbers_are_the_parquets(cells: list[dict], results: Path, committed: bool = False) -> None:
    """Every row and column of every compare table of ``results`` is on the page, shown as the
    report formats it, with the exact value in its data attribute. ``committed``: a page as
    committed, written before hours budgets under one hour got 3 significant digits (then: 2
    decimals, which it may show)."""
    compare_tables = {p.stem: pq.read_table(p) for p in (results / "compare").glob("*.parquet")}
    core = ("by-lives", "by-steps", "by-hours", "literature")
    assert set(core) <= set(compare_tables)
    # (agents-improvement may be empty: one agent across games has no pair)
    assert all(compare_tables[n].num_rows > 0 for n in core) and cells, "nothing to check"
    seen: dict[str, set[tuple[int, str]]] = {name: set() for name in compare_tables}
    texts = {name: report._budget_texts(t.to_pylist()) for name, t in compare_tables.items()}
    for c in cells:
        if c["table"] not in compare_tables:
            continue
        expected = compare_tables[c["table"]].column(c["column"])[c["row"]].as_py()
        where = f"{c['table']} row {c['row']} {c['column']}"
        if expected is None:
            assert c["isNull"], where
        elif isinstance(expected, float):
            assert float(c["value"]) == expected, where
            by = compare_tables[c["table"]].to_pylist()[c["row"]].get("budget_by")
            if c["column"] == "budget" and by in texts[c["table"]]:  # as the table labels its budgets
                shown = texts[c["table"]][by][expected]
                if committed and by == "hours" and c["text"].strip() == f"{expected:,.2f}":
                    shown = f"{expected:,.2f}"
            elif c["tag"] == "TD":  # a cell of a table as read
                shown = report._shown(expected, c["column"])
            else:  # a number of a matched-budget or improvement cell
                shown = report._one(expected)
            assert c["text"].strip() == shown, where
        elif isinstance(expected, int):
            assert int(c["value"]) == expected and c["text"] == report._shown(expected, c["column"]), where
        else:
            assert c["value"] == str(expected) and c["text"] == str(expected), where
        seen[c["table"]].add((c["row"], c["column"]))
    for name, table in compare_tables.items():
        every = {(i, col) for i in range(table.num_rows) for col in table.column_names}
        assert seen[name] == every, f"{name}: cells missing from the page: {sorted(every - seen[name])[:5]}"


def test_report_in_chromium(browser, built):
    results, runs = built
    page = results / "report" / "index.html"
    html = page.read_text()
    assert "http://" not in html and "https://" not in html and "<script" not in html  # no network
    problems, cells, media = check_page(browser, page)
    assert problems == []

    # every figure and every run's best-episode video is on the page, and shows
    pngs = sorted(p.name for p in (results / "plots").glob("*.png"))
    assert sorted(Path(i["src"]).name for i in media["images"]) == pngs
    assert len(media["videos"]) == 2 and all(v["ready"] >= 2 and v["duration"] > 0 for v in media["videos"])
    assert all(v["controls"] and v["muted"] and v["preload"] == "auto" for v in media["videos"])
    assert media["title"] == TITLE and media["h1"] == [TITLE, 0]  # escaped: text, not markup

    # sweeps and experiments: the variant under its sweep; run status as jobs.status gives it
    assert media["groups"] == [f"Sweep {SWEEP}", "Experiments", "Across experiments"]
    states = dict((name, s) for name, s in media["states"])
    assert states["status-exp-a"] == ["published weights"]
    assert states[f"status-{EXPS[1]}"] == [run_status(RunFolder.of(runs, EXPS[1], 0)).state]

    # the numbers on the page are the Parquet's: every row and column of every compare table
    assert_numbers_are_the_parquets(cells, results)


def test_broken_report_is_caught(browser, built, tmp_path):
    """The checks can fail: a figure gone, a video that is no video, a link to nothing."""
    results = tmp_path / "results"
    shutil.copytree(built[0], results)
    gone = next(iter(sorted((results / "plots").glob("learning-curve-*.png"))))
    gone.unlink()
    video = next(iter(sorted((results / "videos").glob("*.mp4"))))
    video.write_bytes(b"not an mp4 at all" * 100)
    page = results / "report" / "index.html"
    page.write_text(page.read_text().replace("</body>", '<img src="../plots/missing.png"></body>'))
    problems, _, _ = check_page(browser, page)
    text = "\n".join(problems)
    assert f"image not shown: ../plots/{gone.name}" in text
    assert "image not shown: ../plots/missing.png" in text
    assert f"video does not play: ../videos/{video.name}" in text
    assert "request failed" in text or "console error" in text


@pytest.mark.unit
def test_report_cli_mistakes_write_nothing(tmp_path, capsys):
    empty = tmp_path / "empty"
    assert main(["report", "--results", str(empty)]) == 2
    assert not (empty / "report").exists()
    assert "no evaluated checkpoints" in capsys.readouterr().err
    results = tmp_path / "results"
    keys = {
        "checkpoint_step": 1000, "checkpoint_frames": 4000, "training_lives": 5, "train_wall_s": 1.0,
        "checkpoint_sha256": "0" * 64, "protocol_id": PROTOCOL.protocol_id, "spec_digest": "d",
        "game": "breakout",
    }  # fmt: skip
    episodes = pa.table({"reward": [1.0, 2.0], "truncated": [False, False]})
    path = tables.partition_dir(results, "summary", "exp-a", 0) / tables.file_name(1000, PROTOCOL.protocol_id)
    tables.write_once(summary_table(keys, episodes, PROTOCOL, {}), path)
    for argv, said in (
        (["--exps", "exp-a nope"], "nope"),
        (["--runs", str(tmp_path / "no-runs")], "does not exist"),
    ):
        assert main(["report", "--results", str(results), *argv]) == 2
        assert said in capsys.readouterr().err
        assert not (results / "report").exists()
    assert main(["report", "--results", str(results)]) == 0
    assert (results / "report" / "index.html").is_file()


AGENT = "atari-agent"
AGENT_GAMES = {"breakout": f"{AGENT}.breakout", "pong": f"{AGENT}.pong"}  # a sweep's cells over env.game
REWARDS = {"breakout": (0, 12), "pong": (-21, -12)}  # episode rewards drawn in [low, high + 4 k)


def _summary_rows(root: Path, exp: str, game: str, seed: int, steps: tuple[int, ...], rng) -> None:
    """One seed's summary rows of ``exp`` (a cell of ``game``) at ``steps``, rewards drawn in
    [0, 12 + 4 k) at its k-th checkpoint."""
    for k, step in enumerate(steps):
        keys = {
            "checkpoint_step": step, "checkpoint_frames": 4 * step, "training_lives": 5 * (k + 1),
            "train_wall_s": 600.0 * (k + 1), "checkpoint_sha256": f"{exp}{seed}{k}".ljust(64, "0"),
            "protocol_id": PROTOCOL.protocol_id, "spec_digest": f"digest-{exp}", "game": game,
        }  # fmt: skip
        rewards = rng.integers(0, 12 + 4 * k, PROTOCOL.episodes).astype(float)
        episodes = pa.table({"reward": rewards, "truncated": np.zeros(PROTOCOL.episodes, bool)})
        path = tables.partition_dir(root, "summary", exp, seed) / tables.file_name(step, PROTOCOL.protocol_id)
        tables.write_once(summary_table(keys, episodes, PROTOCOL, {"agent": {"exp": AGENT}}), path)


@pytest.mark.unit
def test_a_game_not_yet_trained_to_the_aggregates_budget_is_named_beside_it(tmp_path):
    """Audit: mid-sweep, the aggregate at the newest budget was over the games trained that far,
    and the page called it "every game the agent has" with no word of the game left out."""
    rng = np.random.default_rng(2)
    cells = {game: f"{AGENT}.{game}" for game in ("breakout", "pong", "freeway")}
    for game, exp in cells.items():
        for seed in (0, 1):
            _summary_rows(tmp_path, exp, game, seed, (1000,) if game == "freeway" else (1000, 2000), rng)
    compare(tmp_path, list(cells.values()), "steps", PROTOCOL.protocol_id)
    html = report.write_report(tmp_path, None, list(cells.values())).read_text()
    assert "Human-normalised score over games at 2,000 agent steps" in html
    assert (
        "Not in the aggregate at 2,000 agent steps (no seed of theirs trained that far yet): freeway." in html
    )


def _games_results(root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One agent on two games x 2 seeds, two checkpoints each: summary rows with their game
    (analysis.tables), compare's tables by every budget (with those across games), a best
    video of each game (pong's from two seeds: the higher reward is its best)."""
    rng = np.random.default_rng(1)
    for g, (game, exp) in enumerate(AGENT_GAMES.items()):
        for seed in (0, 1):
            for k, step in enumerate((1000, 2000)):
                keys = {
                    "checkpoint_step": step, "checkpoint_frames": 4 * step, "training_lives": 5 * (k + 1),
                    "train_wall_s": 600.0 * (k + 1), "checkpoint_sha256": f"{g}{seed}{k}" * 16,
                    "protocol_id": PROTOCOL.protocol_id, "spec_digest": f"digest-{exp}", "game": game,
                }  # fmt: skip
                low, high = REWARDS[game]
                rewards = rng.integers(low, high + 4 * k, PROTOCOL.episodes).astype(float)
                episodes = pa.table({"reward": rewards, "truncated": np.zeros(PROTOCOL.episodes, bool)})
                path = tables.partition_dir(root, "summary", exp, seed) / tables.file_name(
                    step, PROTOCOL.protocol_id
                )
                tables.write_once(summary_table(keys, episodes, PROTOCOL, {"agent": {"exp": AGENT}}), path)
    for by in BUDGETS:
        compare(root, list(AGENT_GAMES.values()), by, PROTOCOL.protocol_id)
    pong = AGENT_GAMES["pong"]
    _video(root / "videos" / f"best-{pong}-seed-0-step-0000002000-reward--18.mp4", -18.0, monkeypatch)
    _video(root / "videos" / f"best-{pong}-seed-1-step-0000002000-reward--15.mp4", -15.0, monkeypatch)
    _video(
        root / "videos" / AGENT_GAMES["breakout"] / "seed-0" / "step-0000002000-best-episode-3-reward-7.mp4",
        7.0,
        monkeypatch,
    )


SECTION_JS = """(id) => {
  const s = document.getElementById(id);
  return s && {
    images: Array.from(s.querySelectorAll('img'))
      .map(i => ({src: i.getAttribute('src'), width: i.naturalWidth})),
    videos: Array.from(s.querySelectorAll('video'))
      .map(v => ({src: v.getAttribute('src'), ready: v.readyState})),
    captions: Array.from(s.querySelectorAll('video + figcaption')).map(f => f.textContent),
    cells: Array.from(s.querySelectorAll('[data-value]')).filter(e => !e.closest('details')).map(e => ({
      table: e.closest('[data-table]').dataset.table, row: Number(e.dataset.row), column: e.dataset.column,
      value: e.dataset.value, text: e.textContent}))};
}"""


@pytest.fixture(scope="module")
def games_results(tmp_path_factory) -> Path:
    results = tmp_path_factory.mktemp("games") / "results"
    with pytest.MonkeyPatch.context() as mp:
        _games_results(results, mp)
    return results


def test_report_across_games_in_chromium(browser, games_results):
    """An agent on two games: its section's aggregate (newest budget) and per-game numbers are
    the Parquet's, its profile over games shows, each game's best episode plays."""
    results = games_results
    page = report.write_report(results, None, [])
    problems, cells, media = check_page(browser, page)
    assert problems == []  # every image loads (naturalWidth > 0) and every video plays
    assert media["groups"] == ["Experiments", "Across games", "Across experiments"]
    assert media["title"] == "DQN on Atari, 2 games: results"  # not Breakout's own title
    assert_numbers_are_the_parquets(cells, results)  # games, aggregate too: every row and column

    browser_page = browser.new_page()
    try:
        browser_page.goto(page.resolve().as_uri(), wait_until="load", timeout=60_000)
        browser_page.wait_for_function(
            "() => Array.from(document.querySelectorAll('video')).every(v => v.readyState >= 2)",
            timeout=30_000,
        )
        section = browser_page.evaluate(SECTION_JS, f"s-agent-{AGENT}")
    finally:
        browser_page.close()
    assert section, "no section of the agent"
    (profile,) = sorted((results / "plots").glob("profile-games-*.png"))
    assert [Path(i["src"]).name for i in section["images"]] == [profile.name]
    assert all(i["width"] > 0 for i in section["images"])
    pong = AGENT_GAMES["pong"]
    assert [v["src"] for v in section["videos"]] == [
        f"../videos/{AGENT_GAMES['breakout']}/seed-0/step-0000002000-best-episode-3-reward-7.mp4",
        f"../videos/best-{pong}-seed-1-step-0000002000-reward--15.mp4",  # pong's best of its two seeds
    ]
    assert all(v["ready"] >= 2 for v in section["videos"])
    assert [c.split(":")[0] for c in section["captions"]] == ["breakout", "pong"]

    def shown(table: str, row: int, column: str) -> dict:
        (cell,) = [c for c in section["cells"] if (c["table"], c["row"], c["column"]) == (table, row, column)]
        return cell

    # the aggregate's IQM at the newest budget, with its CI, as shown outside the details
    aggregate = pq.read_table(results / "compare" / "aggregate.parquet").to_pylist()
    newest = max(r["budget_steps"] for r in aggregate)
    (i,) = [i for i, r in enumerate(aggregate) if (r["budget_steps"], r["agent"]) == (newest, AGENT)]
    assert newest == 2000 and aggregate[i]["over"] == "own" and aggregate[i]["n_runs"] == 4
    for column in ("iqm", "iqm_ci_low", "iqm_ci_high", "optimality_gap"):
        cell, expected = shown("aggregate", i, column), aggregate[i][column]
        assert float(cell["value"]) == expected and cell["text"] == report._one(expected), column
    # a game's raw score there, beside its reference scores
    games = pq.read_table(results / "compare" / "games.parquet").to_pylist()
    (j,) = [j for j, r in enumerate(games) if (r["budget_steps"], r["game"]) == (newest, "pong")]
    for column in ("reward_iqm", "reward_mean", "human_normalized_iqm", "random_score", "human_score"):
        cell, expected = shown("games", j, column), games[j][column]
        assert float(cell["value"]) == expected and cell["text"] == report._one(expected), column
    assert games[j]["reward_mean"] < 0 and games[j]["random_score"] == -20.7  # pong's own points
    assert {c["row"] for c in section["cells"] if c["table"] == "games"} == {
        j for j, r in enumerate(games) if r["budget_steps"] == newest
    }  # the newest budget outside the details; every budget inside them


def test_a_publication_carries_the_comparison_across_games(games_results, tmp_path):
    """Publish rebuilds compare in the publication: its tables across games, the profile over
    games and each game's videos are there, and its page has the agent's section."""
    from analysis.publish import _publish_into

    exps = list(AGENT_GAMES.values())
    build = tmp_path / "published"  # the agent's experiments kept from a publication: games_results
    done = _publish_into([], games_results, [], exps, exps, games_results, build, PROTOCOL, "iqm", [])
    for name in ("games", "aggregate", "agents-improvement"):
        for suffix in (".parquet", ".csv", ".md"):
            assert build / "compare" / f"{name}{suffix}" in done.files, name
    assert pq.read_table(build / "compare" / "games.parquet").equals(
        pq.read_table(games_results / "compare" / "games.parquet")
    )
    (profile,) = sorted((games_results / "plots").glob("profile-games-*.png"))
    assert build / "plots" / profile.name in done.files and (build / "plots" / profile.name).is_file()
    html = (build / "report" / "index.html").read_text()
    assert f'id="s-agent-{AGENT}"' in html and f'src="../plots/{profile.name}"' in html
    for video in sorted((games_results / "videos").rglob("*.mp4")):
        assert (build / video.relative_to(games_results)).is_file(), video.name


PUBLISHED = ROOT / "results" / "published"


def test_the_published_report_opens_in_chromium(browser):
    """The page the README shows, as committed: every figure and best-episode video loads and
    plays, nothing on it fails, and its numbers are its own Parquet tables'."""
    problems, cells, media = check_page(browser, PUBLISHED / "report" / "index.html")
    assert problems == []
    pngs = sorted(p.name for p in (PUBLISHED / "plots").glob("*.png"))
    assert pngs and sorted(Path(i["src"]).name for i in media["images"]) == pngs
    mp4s = sorted(p.name for p in (PUBLISHED / "videos").glob("*.mp4"))
    assert mp4s and sorted(Path(v["src"]).name for v in media["videos"]) == mp4s
    html = (PUBLISHED / "report" / "index.html").read_text()
    assert "http://" not in html and "https://" not in html and "<script" not in html  # no network
    mark = json.loads((PUBLISHED / ".publication.json").read_text())
    for experiment in mark["experiments"]:  # every published experiment has its section
        assert f'id="s-exp-{experiment}"' in html, experiment
    assert_numbers_are_the_parquets(cells, PUBLISHED, committed=True)


@pytest.mark.unit
def test_every_file_the_readme_links_exists():
    """Published figures carry a digest of their experiments in their names: a publish that
    adds one renames them, and the manual's images would point at nothing. The manual is
    README.md and the pages of docs/ it links: every relative link of each, resolved from the
    page's own folder, must exist, and every page of docs/ must be linked from the README."""
    import re

    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    missing, linked, images = [], set(), 0
    for page in pages:
        text = page.read_text()
        targets = {t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text)}
        local = sorted(t for t in targets if t and not re.match(r"[a-z]+://", t))
        images += sum(t.endswith(".png") for t in local)
        for t in local:
            target = (page.parent / t).resolve()
            if page.name == "README.md":
                linked.add(target)
            if not target.exists():
                missing.append(f"{page.relative_to(ROOT)}: {t}")
    assert images > 0
    assert missing == [], f"the manual links to files that are not there: {missing}"
    unlinked = [p.name for p in pages[1:] if p.resolve() not in linked]
    assert unlinked == [], f"docs pages the README does not link: {unlinked}"


def test_a_publish_with_pairs_of_two_games_is_refused_before_anything_is_written(games_results, tmp_path):
    """Review: PAIRS of two games passed publish's checks and raised in the build's compare,
    a traceback after every run had been copied."""
    from analysis.publish import publish

    breakout, pong = AGENT_GAMES["breakout"], AGENT_GAMES["pong"]
    out = tmp_path / "pub" / "published"
    with pytest.raises(
        LookupError, match=rf"PAIRS {breakout}:{pong}: {breakout} is breakout and {pong} is pong"
    ):
        publish(tmp_path / "runs", games_results, [breakout, pong], out, PROTOCOL, pairs=[(breakout, pong)])
    assert not out.exists() and not (tmp_path / "pub").exists()


@pytest.mark.unit
def test_the_open_budget_table_is_steps_across_games_and_lives_for_one_game(games_results):
    """The matched-budget table open on the page is make compare's default BY: agent steps for
    a group of several games (a life is another thing in each), training lives for one game."""

    def html_of(experiments: list[str]) -> str:
        return report.write_report(games_results, None, experiments).read_text()

    def budget_headings(experiments: list[str]) -> list[str]:
        html = html_of(experiments)
        return re.findall(r"(<h4>|<summary>)Evaluation reward at matched budgets \(by (\w+)\)", html)

    both = budget_headings([])
    assert both[0] == ("<h4>", "steps") and ("<summary>", "lives") in both
    one = budget_headings([AGENT_GAMES["breakout"]])
    assert one[0] == ("<h4>", "lives") and ("<summary>", "steps") in one
    # the lives table of several games says what a life is in each (pong has none)
    assert "in pong (no lives) a training life is a whole game" in html_of([])
    assert "Training lives across" not in html_of([AGENT_GAMES["breakout"]])


@pytest.mark.unit
def test_the_lives_note_names_the_games_of_the_tables_own_columns(games_results, tmp_path):
    """Audit: the note took its games from the page's group, so a lives table of the Breakout
    experiments alone (the last make compare's) was said to be across breakout and pong."""
    results = tmp_path / "results"
    shutil.copytree(games_results, results)
    compare(results, [AGENT_GAMES["breakout"]], "lives", PROTOCOL.protocol_id)
    html = report.write_report(results, None, list(AGENT_GAMES.values())).read_text()
    assert 'data-table="by-lives"' in html and "Training lives across" not in html


@pytest.mark.unit
def test_make_report_of_a_publication_never_takes_this_checkouts_runs(tmp_path):
    """With ./runs present, make report RESULTS=<a publication> showed the live runs' status on
    the publication's page; its own runs/ are what it stands for. RUNS given: taken as given."""
    import subprocess

    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    (tmp_path / "pyproject.toml").write_text("")  # what the venv rule depends on (make -n)
    (tmp_path / "runs").mkdir()
    (tmp_path / "pub").mkdir()
    (tmp_path / "pub" / report.PUBLICATION_MARKER).write_text("{}")

    env = user_shell_env()  # as a user's shell runs it

    def runs_passed(*given: str) -> str:
        out = subprocess.run(
            ["make", "-n", "report", *given], cwd=tmp_path, capture_output=True, text=True, env=env
        )
        (line,) = [ln for ln in out.stdout.splitlines() if "analysis report" in ln]
        return re.search(r'--runs "([^"]*)"', line)[1]

    assert runs_passed() == "$RUNS"  # results/: the checkout's own runs
    assert runs_passed("RESULTS=pub") == ""  # a publication: its own runs/
    assert runs_passed("RESULTS=pub", "RUNS=runs") == "$RUNS"
