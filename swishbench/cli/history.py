"""`swishbench history ...` and `swishbench record`: the results store over commits.

``record`` (and ``--record STORE`` on run, sweep, stress and gate) appends results;
``history run`` backfills past commits; ``history show`` prints each series with its steps;
``history publish`` writes the static dashboard; ``history export`` writes Bencher's or
pytest-benchmark's format.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.cli.console import console, out, progress_bar
from swishbench.errors import ConfigError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Results over commits: backfill, trend and steps, dashboard, exports.")
STORE_HELP = "the results store (an SQLite file, made where missing)"


def record_result(store_path: Path | None, data: dict, source: str) -> None:
    """``--record STORE`` of run, sweep, stress and gate: append ``data`` and say so."""
    if store_path is None:
        return
    from swishbench.harness.history import ingest
    from swishbench.harness.history.store import Store

    from swishbench.harness.history.search import warm

    with Store(store_path) as store:
        rid = store.add(ingest.from_dict(data, source))
        if rid:
            warm(store, data.get("scene", {}).get("name") if isinstance(data.get("scene"), dict) else None)
    console.print(f"recorded in {store_path} as record {rid}" if rid else f"already in {store_path} (same content)")


def record(
    files: list[Path] = typer.Argument(..., help="result JSON files or folders of them (searched recursively)"),
    store_path: Path = typer.Option(..., "--store", help=STORE_HELP),
) -> None:
    """Append result files to the store (run/1, run/2, sweep/1, stress/1, gate/2, pytest-benchmark);
    every other file is listed as skipped with the reason. Re-recording a file is a no-op."""
    from swishbench.harness.history import ingest
    from swishbench.harness.history.store import Store

    added = same = skipped = 0
    with Store(store_path) as store:
        for path, got in ingest.scan(files):
            if isinstance(got, str):
                skipped += 1
                console.print(f"skipped {path}: {got}", highlight=False)
                continue
            rid = store.add(got)
            added += rid is not None
            same += rid is None
            if got.machine_key.startswith("unidentified"):
                console.print(f"{path}: its machine has no cpu_id: stored as {got.machine_key!r}, never joined "
                              "with identified records", highlight=False)
        if added:  # `history show` then answers from the searches kept in the store
            from swishbench.harness.history.search import warm

            warm(store)
    console.print(f"{added} recorded, {same} already there, {skipped} skipped: {store_path} holds "
                  f"{Store(store_path).count()} records")


@app.command("import")
def import_cmd(
    files: list[Path] = typer.Argument(..., help="result JSON files or folders"),
    store_path: Path = typer.Option(..., "--store", help=STORE_HELP),
) -> None:
    """The same as `swishbench record`."""
    record(files, store_path)


@app.command("run")
def run_cmd(
    scene: str = typer.Argument(..., help="scene TOML, as each commit's `swishbench run` takes it (a shipped "
                                          "name such as gate.toml is resolved by that commit's own harness)"),
    commits: str = typer.Option(..., "--commits", help="A..B (first-parent, oldest first), one revision, or a "
                                                       "file of hashes one a line"),
    store_path: Path = typer.Option(..., "--store", help=STORE_HELP),
    artifacts: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache shared by every "
                                                                       "commit (default: the user cache)"),
    time_budget: float = typer.Option(1200.0, "--time-budget", help="seconds: no commit is started that would "
                                                                    "run past it; re-run to resume"),
    repeat: int = typer.Option(1, "--repeat", min=1, help="runs a commit (each its own process)"),
    timeout: float = typer.Option(900.0, "--timeout", help="seconds one commit's run may take"),
    repo: Path = typer.Option(Path("."), "--repo", help="the git repository"),
) -> None:
    """Measure past commits, each by its own harness in its own process, into the store; a
    commit that cannot run the scene is recorded as failed with its reason; resumable."""
    from swishbench.harness.history.backfill import backfill, commits_of
    from swishbench.harness.history.store import Store
    from swishbench.harness.scene.artifacts import default_root

    shas = commits_of(repo.resolve(), commits)
    with Store(store_path) as store, progress_bar("commits") as bar:
        task = bar.add_task(f"history run {scene}", total=len(shas) * repeat)

        def tick(done, total, what):
            bar.update(task, completed=done, total=total, description=what)

        summary = backfill(repo.resolve(), scene, shas, store, (artifacts or default_root()).resolve(),
                           time_budget_s=time_budget, repeat=repeat, timeout=timeout, progress=tick)
    console.print(f"{summary['measured']} measured, {summary['failed']} failed, {summary['skipped']} already in the "
                  f"store, {summary['left']} left by the time budget, in {summary['wall_s']:.0f} s "
                  f"({summary['machine']})", highlight=False)
    if summary["left"]:
        console.print("the time budget ended the backfill: run the same command again to go on")
        raise typer.Exit(3)


@app.command("show")
def show(
    store_path: Path = typer.Argument(..., help="the results store"),
    scene: Optional[str] = typer.Option(None, "--scene", help="scene name (default: every scene)"),
    backend: Optional[str] = typer.Option(None, "--backend", help="columns containing this text"),
    stage: Optional[str] = typer.Option(None, "--stage", help="steps containing this text"),
    metric: str = typer.Option("median_us", "--metric", help="median_us (time), or an accuracy figure "
                                                             "(vertex_rmse_mm, ...), ratio_p25 (gates)"),
    machine: Optional[str] = typer.Option(None, "--machine", help="machine keys containing this text"),
    absolute: bool = typer.Option(False, "--absolute", help="search steps in the figures themselves, not "
                                                            "relative to each run's common factor"),
    plot: Optional[Path] = typer.Option(None, "--plot", help="also write a PNG per series into this folder"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write the series and their steps as JSON"),
) -> None:
    """Each series (one machine, scene, column, step) over commits, with the step changes found in it.

    Steps are searched relative to each run's common factor (what moved every stage of a run at
    once: a slow episode of the machine), which is shown as a series of its own; --absolute
    searches the figures themselves."""
    from swishbench.harness.history.search import search
    from swishbench.harness.history.series import load_series
    from swishbench.harness.history.store import Store
    from swishbench.harness.report.history_report import series_table

    with Store(store_path, create=False) as store:
        # the common factor is every series' of the run, whichever are shown
        every, failed = load_series(store, scene=scene, machine=machine, metric=metric)
        shown = {id(s) for s in every if (not backend or backend in s.column) and (not stage or stage in s.step)}
        if not shown:
            raise ConfigError(f"{store_path}: no series of metric {metric!r} match (scene {scene}, backend {backend}, "
                              f"stage {stage}, machine {machine})")
        results = search(store, every, absolute)  # every series, then the runs' common factors
        searched = [r for r in results[:len(every)] if id(r[0]) in shown] + results[len(every):]
    note = "" if absolute else "steps searched relative to the run's common factor"
    found_all, dump = [], []
    for s, rel, found in searched:
        found_all.append((s, found))
        out.print(series_table(s, found, note if rel is not s else ""))
        dump.append({"machine": s.machine, "scene": s.scene, "scene_hash": s.scene_hash, "column": s.column,
                     "step": s.step, "metric": s.metric, "unit": s.unit, "relative_to_common_factor": rel is not s,
                     "points": [p.__dict__ for p in s.points], "steps": [f.as_dict() for f in found]})
    for r in failed:
        console.print(f"failed: {(r.git_commit or '?')[:10]} on {r.machine_key}: {r.reason}", highlight=False)
    if plot:
        from swishbench.harness.report.history_report import write_plots

        for p in write_plots(found_all, plot):
            console.print(f"wrote {p}")
    if json_path:
        json_path.write_text(json.dumps(dump, indent=1) + "\n")
        console.print(f"wrote {json_path}")


def figures_of_record(store, root: Path | None = None) -> list[dict]:
    """Per scene and identified machine, the newest committed run record's frame (us per
    player, with its interval) and vertex RMSE a column: the rows of the README's table."""
    newest: dict[tuple, object] = {}
    for r in store.records(kind="run", status="ok"):
        if r.dirty is False and r.git_commit and not r.machine_key.startswith("unidentified"):
            newest[(r.scene, r.machine_key)] = r  # records come oldest first: the last one stays
    picked = sorted(newest.values(), key=lambda r: (r.scene or "", r.machine_key))
    figures = store.figures([r.id for r in picked])
    rows = []
    for r in picked:
        by = {(f.column, f.step, f.metric): f for f in figures[r.id]}
        for column in dict.fromkeys(f.column for f in figures[r.id]):
            frame = by.get((column, "frame", "median_us"))
            if frame is None or not frame.players:
                continue
            rmse = by.get((column, "accuracy", "vertex_rmse_mm"))
            source = Path(r.source or "?")
            if root is not None and source.is_absolute() and source.is_relative_to(root):
                source = source.relative_to(root)
            rows.append({"scene": r.scene, "column": column, "players": frame.players,
                         "frame_us": frame.value / frame.players,
                         "frame_lo": frame.lo / frame.players if frame.lo is not None else None,
                         "frame_hi": frame.hi / frame.players if frame.hi is not None else None,
                         "vertex_rmse_mm": rmse.value if rmse else None, "commit": r.git_commit, "dirty": r.dirty,
                         "date": r.commit_time or r.created, "machine": r.machine_key, "source": str(source)})
    return rows


@app.command("table")
def table_cmd(
    store_path: Path = typer.Argument(..., help="the results store"),
) -> None:
    """The figures of record as one Markdown table (the README's is generated so): per scene and
    identified machine, the newest committed run's frame and accuracy a column."""
    from swishbench.harness.history.store import Store
    from swishbench.harness.report.history_report import records_table

    with Store(store_path, create=False) as store:
        out.print(records_table(figures_of_record(store, Path.cwd())), soft_wrap=True, markup=False, highlight=False)


@app.command("publish")
def publish_cmd(
    store_path: Path = typer.Argument(..., help="the results store"),
    html: Path = typer.Option(..., "--html", help="the folder of the static site (open its index.html)"),
    scene: Optional[str] = typer.Option(None, "--scene", help="one scene only"),
) -> None:
    """Write the dashboard: a page per scene, a plot per stage over commits, steps marked, accuracy
    beside speed, a machine filter; no server needed."""
    from swishbench.harness.history.publish import publish
    from swishbench.harness.history.store import Store

    with Store(store_path, create=False) as store:
        pages = publish(store, html, scene=scene)
    console.print(f"wrote {len(pages)} pages: open {html / 'index.html'}")


@app.command("export")
def export_cmd(
    store_path: Path = typer.Argument(..., help="the results store"),
    to: str = typer.Option(..., "--format", help="bencher (Bencher Metric Format) or pytest-benchmark"),
    out_dir: Path = typer.Option(..., "--out", help="folder: one JSON a record"),
    scene: Optional[str] = typer.Option(None, "--scene"),
    commit: Optional[str] = typer.Option(None, "--commit", help="only the records of commits starting so"),
    last: Optional[int] = typer.Option(None, "--last", help="only the newest N records"),
) -> None:
    """Records in Bencher's or pytest-benchmark's JSON, one file a record."""
    from swishbench.harness.history import export
    from swishbench.harness.history.store import Store

    writers = {"bencher": export.bencher, "pytest-benchmark": export.pytest_benchmark}
    if to not in writers:
        raise ConfigError(f"--format: {to!r} is not one of {', '.join(writers)}")
    with Store(store_path, create=False) as store:
        records = [r for r in store.records(scene=scene, status="ok")
                   if commit is None or (r.git_commit or "").startswith(commit)]
        records = records[-last:] if last else records
        figures = store.figures([r.id for r in records])
    if not records:
        raise ConfigError(f"{store_path}: no records match (scene {scene}, commit {commit})")
    out_dir.mkdir(parents=True, exist_ok=True)
    for r in records:
        path = out_dir / f"{r.id:06d}-{(r.git_commit or 'nocommit')[:10]}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(writers[to](r, figures[r.id]), indent=1) + "\n")
        tmp.replace(path)
    console.print(f"wrote {len(records)} {to} files into {out_dir}")
