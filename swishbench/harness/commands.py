"""`swishbench run` and `swishbench plan` (registered on the main typer app)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from swishbench.errors import ConfigError


def _players(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--players: expected comma-separated player counts like 1,22,93,1024, got {text!r}") from None
    if not values or min(values) < 1:
        raise ConfigError(f"--players: every count must be >= 1, got {text!r}")
    return values


def _threshold(text: str) -> float:
    """'10%' or '0.1' -> 0.1."""
    try:
        value = float(text.rstrip("%")) / (100.0 if text.endswith("%") else 1.0)
    except ValueError:
        raise ConfigError(f"--threshold: expected a percentage like 10% or a fraction like 0.1, got {text!r}") from None
    if not 0.0 < value < 10.0:
        raise ConfigError(f"--threshold: must be above 0, got {text!r}")
    return value


def _accepted_default() -> Path:
    from swishbench.config import presets_dir

    return presets_dir() / "accepted_regressions.toml"


def _write_json(path: Path, data: dict, schema: dict) -> None:
    from swishbench.harness.schema import validate

    validate(data, schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


# Backends run interleaved in one process, each with its own thread pool (numba's,
# OpenBLAS's under numpy, torch's OpenMP). Threads that spin-wait after a call steal the
# cores from the next backend's pool: measured on 2 cores, numba's frame went from 0.04 ms
# to 1.6 ms per player next to torch, and numpy's deform was 7x slower with two OpenBLAS
# threads than with one. So, unless the user set them: OpenMP threads sleep when idle,
# and numpy's BLAS runs one thread (the reference's speed is not the point of a run).
# But a sleeping pool is woken by every parallel region: on the dev VM that cost 60-100 us a
# region (an empty numba prange after a 50 us gap: 77 us PASSIVE, 1.1 us spinning), several
# per frame. So idle threads spin a short while before they sleep, as a game engine's job
# system does: GOMP_SPINCOUNT=20000 kept a region after a 300 us gap at 1.1 us, and let the
# threads sleep after 600 us (libgomp: numba's omp layer and torch's CPU ops); a frame's
# stages run back to back on an awake pool, and another backend's pool gets the cores
# back within a millisecond.
THREAD_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "20000", "OPENBLAS_NUM_THREADS": "1"}


def apply_thread_env() -> dict:
    """Set THREAD_ENV defaults before any framework loads; returns what is in effect."""
    import os

    for key, value in THREAD_ENV.items():
        os.environ.setdefault(key, value)
    return {key: os.environ[key] for key in THREAD_ENV}


def register(app: typer.Typer, console, out, progress_bar) -> None:
    @app.command()
    def run(
        scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (or a shipped name, e.g. madden21.toml); "
                                                               "default: the embedded default scene"),
        backends: Optional[str] = typer.Option(None, "--backends", help="comma-separated backend columns of the scene"),
        players: Optional[str] = typer.Option(None, "--players", help="sweep player counts, e.g. 1,22,93,1024"),
        json_path: Optional[Path] = typer.Option(None, "--json", help="write the swishbench.run/2 JSON here"),
        markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write the tables as Markdown here"),
        plot_dir: Optional[Path] = typer.Option(None, "--plot", help="write PNG charts into this directory"),
        artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache "
                                                                             "(default: scene's, $SWISHBENCH_CACHE, ~/.cache/swishbench)"),
        cold_cache: bool = typer.Option(False, "--cold-cache", help="also take cold-cache samples (each after a "
                                                                   "cache flush), beside the warm ones"),
    ) -> None:
        """Run a scene on every selected backend and print Swish's tables side by side, with accuracy."""
        thread_env = apply_thread_env()
        from swishbench.harness import run as harness
        from swishbench.harness.report import markdown, terminal
        from swishbench.harness.scene import load_scene

        scene, source = load_scene(scene_file)
        if cold_cache:
            scene = scene.model_copy(update={"measure": scene.measure.model_copy(update={"cold_cache": True})})
        sweep = _players(players)
        prepared = harness.prepare(scene, source, backends.split(",") if backends else None, artifacts_dir)
        arts = _ensure_with_progress(harness, prepared, console, progress_bar)
        for a in arts.values():
            state = "cached: nothing re-baked or re-trained" if a.model_cached else (
                "bake cached, trained now" if a.bake_cached else "baked and trained now")
            console.print(f"{a.asset}: {state} ({a.directory})")
        with progress_bar("rounds") as bar:
            n_points = (len(sweep) if sweep else 0) + 1
            task = bar.add_task("measure", total=scene.measure.rounds * len(prepared.specs) * n_points)

            def tick(r, col):
                bar.update(task, advance=1, description=f"measure {col.name} (round {r + 1})")

            result = harness.run(prepared, arts, sweep, progress=tick)
        result["machine"]["thread_env"] = thread_env
        out.print(terminal(result, out.width))
        if json_path:
            from swishbench.harness.schema import RUN_SCHEMA

            _write_json(json_path, result, RUN_SCHEMA)
            console.print(f"wrote {json_path}")
        if markdown_path:
            markdown_path.parent.mkdir(parents=True, exist_ok=True)
            markdown_path.write_text(markdown(result))
            console.print(f"wrote {markdown_path}")
        if plot_dir:
            from swishbench.harness.plots import write_plots

            for p in write_plots(result, plot_dir):
                console.print(f"wrote {p}")

    @app.command()
    def sweep(
        scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (or a shipped name, e.g. tradeoff.toml); "
                                                               "its [sweep] table gives the axes"),
        vary: Optional[list[str]] = typer.Option(None, "--vary", help="an axis and its values, KEY=V1,V2 "
                                                                      "(repeatable): precision, components, "
                                                                      "hidden_width, hidden_depth, database_size, "
                                                                      "vq_block, vq_codebook, texture, decay, players"),
        budget_mm: Optional[float] = typer.Option(None, "--budget-mm", help="per column: the fastest point within "
                                                                            "this vertex RMSE [mm]"),
        budget_us: Optional[float] = typer.Option(None, "--budget-us", help="per column: the most accurate point "
                                                                            "within this frame cost [us per player]"),
        backends: Optional[str] = typer.Option(None, "--backends", help="comma-separated backend columns of the scene"),
        json_path: Optional[Path] = typer.Option(None, "--json", help="write the swishbench.sweep/1 JSON here"),
        markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write the tables as Markdown here"),
        plot_dir: Optional[Path] = typer.Option(None, "--plot", help="write the scatter plots with the fronts here"),
        artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
    ) -> None:
        """Measure the speed/accuracy trade over the sweep's points; Pareto fronts and budget answers."""
        thread_env = apply_thread_env()
        from swishbench.harness import run as harness
        from swishbench.harness import sweep as sweep_mod
        from swishbench.harness import sweep_report
        from swishbench.harness.scene import load_scene
        from swishbench.harness.schema import SWEEP_SCHEMA
        from swishbench.harness.sweep_spec import parse_table, parse_vary

        scene, source = load_scene(scene_file)
        spec = parse_vary(list(vary or []), parse_table(scene.sweep, source))
        for name, value in (("--budget-mm", budget_mm), ("--budget-us", budget_us)):
            if value is not None and not value > 0:
                raise ConfigError(f"{name}: must be a positive number, got {value}")
        prepared = harness.prepare(scene, source, backends.split(",") if backends else None, artifacts_dir)
        points = spec.points()
        console.print(f"sweep: {len(points)} points x {len(prepared.specs)} columns over {', '.join(spec.axes())}")

        def on_models(values, found):
            for asset, was_cached in found.items():
                console.print(f"  models for {values}: {asset} " + ("cached" if was_cached else "trained now"))

        with progress_bar("points") as bar:
            task = bar.add_task("sweep", total=len(points))
            result = sweep_mod.run_sweep(prepared, spec, budget_mm, budget_us,
                                         progress=lambda done, total: bar.update(task, completed=done),
                                         on_models=on_models)
        result["machine"]["thread_env"] = thread_env
        out.print(sweep_report.terminal(result))
        if json_path:
            _write_json(json_path, result, SWEEP_SCHEMA)
            console.print(f"wrote {json_path}")
        if markdown_path:
            markdown_path.parent.mkdir(parents=True, exist_ok=True)
            markdown_path.write_text(sweep_report.markdown(result))
            console.print(f"wrote {markdown_path}")
        if plot_dir:
            for p in sweep_report.write_plots(result, plot_dir):
                console.print(f"wrote {p}")

    @app.command()
    def stress(
        target: Optional[Path] = typer.Argument(None, help="a scene TOML (its first asset's model and bake) or a "
                                                           "model file (.h5, no ground truth); default: the default scene"),
        backends: Optional[str] = typer.Option(None, "--backends", help="backend:device:dtype list, e.g. "
                                                                        "numba:cpu:float32,torch:cuda:float16 "
                                                                        "(default: every available one on the CPU)"),
        cases: Optional[str] = typer.Option(None, "--cases", help="comma-separated case names (default: all)"),
        cuda: bool = typer.Option(False, "--cuda", help="with the default backends: the CUDA ones too"),
        json_path: Optional[Path] = typer.Option(None, "--json", help="write the map as JSON here"),
        artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
    ) -> None:
        """Drive every backend and dtype through the inputs where numerics break; print the stability map."""
        apply_thread_env()
        from swishbench.harness import stress as stress_mod
        from swishbench.harness.stress_report import terminal as stress_terminal

        chosen = [c.strip() for c in cases.split(",")] if cases else None
        unknown = [c for c in chosen or [] if c not in stress_mod.CASE_NAMES]
        if unknown:
            raise ConfigError(f"--cases: unknown case '{unknown[0]}'; cases: {', '.join(stress_mod.CASE_NAMES)}")
        targets = stress_mod.targets_for(backends.split(",") if backends else None,
                                         devices=("cpu", "cuda") if cuda else ("cpu",))
        model, eval_set, limits, source = stress_mod.load_target(target, artifacts_dir)
        n = len(chosen or stress_mod.CASE_NAMES) * len(targets)
        with progress_bar("cells") as bar:
            task = bar.add_task("stress", total=n)
            result = stress_mod.run_stress(model, eval_set, limits, targets, chosen,
                                           progress=lambda done, total, case, label: bar.update(
                                               task, completed=done, description=f"{case} on {label}"))
        from swishbench.machine import machine_info

        result.update(schema="swishbench.stress/1", source=source, machine=machine_info())
        out.print(stress_terminal(result))
        if json_path:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps(result, indent=1) + "\n")
            console.print(f"wrote {json_path}")

    @app.command("compare")
    def compare_cmd(
        base: Path = typer.Argument(..., help="the baseline: swishbench run JSON or pytest-benchmark JSON"),
        new: Path = typer.Argument(..., help="the result to judge, of the same kind"),
        threshold: str = typer.Option("10%", "--threshold", help="smallest slowdown that fails, e.g. 10% or 0.1"),
        alpha: float = typer.Option(0.01, "--alpha", help="significance of the Mann-Whitney test"),
        normalize: bool = typer.Option(False, "--normalize", help="divide ratios by the calibration workload's ratio "
                                                                  "(a baseline from another day or machine)"),
        accepted: Optional[Path] = typer.Option(None, "--accepted", help="accepted regressions TOML (default: "
                                                                         "bench_configs/accepted_regressions.toml)"),
        markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write a report fit for a PR comment"),
        json_path: Optional[Path] = typer.Option(None, "--json", help="write the comparison as JSON"),
    ) -> None:
        """Per column and step: ratio of medians with its 95% interval, p-value and verdict; exit 1 on a regression."""
        from swishbench.harness import compare as cmp_mod
        from swishbench.harness.results import load

        t = _threshold(threshold)
        if not 0.0 < alpha < 1.0:
            raise ConfigError(f"--alpha: must be in (0, 1), got {alpha}")
        a, b = load(base), load(new)
        if a.kind != b.kind and "pytest-benchmark" in (a.kind, b.kind):
            raise ConfigError(f"{base} is {a.kind} and {new} is {b.kind}: compare results of one kind")
        if a.scene and b.scene and a.scene != b.scene:
            raise ConfigError(f"{base} measured scene '{a.scene}', {new} scene '{b.scene}': compare one scene")
        result = cmp_mod.compare(a, b, t, alpha, normalize, cmp_mod.load_accepted(accepted or _accepted_default()))
        out.print(cmp_mod.terminal(result))
        if markdown_path:
            markdown_path.parent.mkdir(parents=True, exist_ok=True)
            markdown_path.write_text(cmp_mod.markdown(result))
            console.print(f"wrote {markdown_path}")
        if json_path:
            json_path.write_text(json.dumps(result.as_dict(), indent=1) + "\n")
        raise typer.Exit(result.exit_code())

    @app.command("gate-worker", hidden=True)
    def gate_worker_cmd(
        scene_file: Path = typer.Argument(..., help="scene TOML"),
        backends: Optional[str] = typer.Option(None, "--backends", help="comma-separated backend columns"),
        artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
    ) -> None:
        """The gate's measuring process (one JSON line per round asked for on stdin)."""
        apply_thread_env()
        import contextlib
        import sys as _sys

        from swishbench.harness.gate_worker import serve

        protocol = _sys.stdout
        with contextlib.redirect_stdout(_sys.stderr):  # only the protocol's lines go to stdout
            serve(scene_file, backends.split(",") if backends else None, artifacts_dir, _sys.stdin, protocol)

    @app.command("gate")
    def gate_cmd(
        scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (default: bench_configs/gate.toml)"),
        base: str = typer.Option(..., "--base", help="the base revision, e.g. HEAD~1 or main"),
        threshold: str = typer.Option("10%", "--threshold", help="smallest slowdown that fails"),
        alpha: float = typer.Option(0.01, "--alpha", help="significance of the Mann-Whitney test"),
        time_budget: float = typer.Option(300.0, "--time-budget", help="seconds of measuring (processes keep "
                                                                       "alternating until every interval is narrower "
                                                                       "than the threshold or this runs out)"),
        stages: Optional[str] = typer.Option(None, "--stages", help="comma-separated steps to gate (default: all)"),
        backends: Optional[str] = typer.Option(None, "--backends", help="comma-separated backend columns"),
        allow_dirty: bool = typer.Option(False, "--allow-dirty", help="measure uncommitted changes as the head"),
        artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
        markdown_path: Optional[Path] = typer.Option(None, "--markdown", help="write the report (PR comment) here"),
        json_path: Optional[Path] = typer.Option(None, "--json", help="write the gate's result as JSON"),
        keep: Optional[Path] = typer.Option(None, "--keep", help="keep every process's run JSON in this directory"),
    ) -> None:
        """Run base and head interleaved on this machine until the ratios resolve; exit 1 on a regression."""
        apply_thread_env()
        from swishbench.harness import compare as cmp_mod
        from swishbench.harness import gate as gate_mod
        from swishbench.harness.scene import resolve_path

        t = _threshold(threshold)
        scene = resolve_path(scene_file or "gate.toml")
        if not scene.is_file():
            raise ConfigError(f"{scene}: no such scene file")
        gate_mod.preflight(base, None, allow_dirty)  # no such revision, a dirty worktree: before any work
        with progress_bar("pairs") as bar:
            task = bar.add_task("gate (base/head pairs)", total=None)

            def tick(pairs, width, seconds):
                text = "" if width is None else f", widest interval {100 * width:.1f}% (runs until every one lies on one side of {100 * (1 + t):g}%)"
                bar.update(task, completed=pairs, description=f"gate: {pairs} pairs{text}")

            result = gate_mod.gate(scene, base, threshold=t, alpha=alpha, time_budget_s=time_budget,
                                   stages=stages.split(",") if stages else None,
                                   backends=backends.split(",") if backends else None, artifacts=artifacts_dir,
                                   allow_dirty=allow_dirty, accepted=_accepted_default(), progress=tick, keep=keep)
        comparison = result["comparison"]
        out.print(cmp_mod.terminal(comparison))
        unit = "pairs of rounds" if result["mode"] == "paired rounds" else "pairs of processes"
        pinned = "" if result.get("pinned_cpu") is None else f", measuring threads pinned to CPU {result['pinned_cpu']}"
        method = f"{result['pairs']} {unit} ({result['mode']}; each round's {result['round_statistic']}{pinned})"
        console.print(f"{method} in {result['wall_s']:.0f} s; "
                      + ("every step decided" if result["resolved"]
                         else "not every step decided within the budget (an interval straddles 1 + threshold)"))
        head = f"{result['head_sha'][:10]}" + (" with uncommitted changes" if result.get("head_dirty") else "")
        title = f"swishbench gate: {head} against {base} ({result['base_sha'][:10]})"
        if markdown_path:
            markdown_path.parent.mkdir(parents=True, exist_ok=True)
            markdown_path.write_text(cmp_mod.markdown(comparison, title, method=f"Samples: {method}."))
            console.print(f"wrote {markdown_path}")
        if json_path:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(gate_mod.to_json(result) + "\n")
        raise typer.Exit(comparison.exit_code())

    @app.command()
    def plan(
        scene_file: Optional[Path] = typer.Argument(None, help="scene TOML (default: the embedded default scene)"),
        json_path: Optional[Path] = typer.Option(None, "--json", help="write the plan as JSON here"),
        artifacts_dir: Optional[Path] = typer.Option(None, "--artifacts", help="bakes and models cache"),
    ) -> None:
        """What a scene requires, without running it: assets (cached or not), stages, allocations."""
        from swishbench.harness import run as harness
        from swishbench.harness.plan import make_plan, plan_renderable
        from swishbench.harness.scene import load_scene
        from swishbench.harness.schema import PLAN_SCHEMA

        scene, source = load_scene(scene_file)
        result = make_plan(harness.prepare(scene, source, None, artifacts_dir, check_backends=False))
        out.print(plan_renderable(result))
        if json_path:
            _write_json(json_path, result, PLAN_SCHEMA)
            console.print(f"wrote {json_path}")


def _ensure_with_progress(harness, prepared, console, progress_bar) -> dict:
    """Bake and train what is missing, with progress bars (poses/s, epochs/s, ETA)."""
    from swishbench.harness import artifacts

    missing = [a for a in prepared.scene.assets() if not artifacts.locate(prepared.cfg, a, prepared.root).model_cached]
    if not missing:
        return harness.ensure_artifacts(prepared)
    with progress_bar("steps") as bar:
        tasks: dict = {}

        def on_bake(asset, done, total):
            key = ("bake", asset)
            if key not in tasks:
                tasks[key] = bar.add_task(f"bake {asset} (poses)", total=total)
            bar.update(tasks[key], completed=done, total=total)

        def on_train(asset, epoch, total):
            key = ("train", asset)
            if key not in tasks:
                tasks[key] = bar.add_task(f"train {asset} (epochs)", total=total)
            bar.update(tasks[key], completed=epoch, total=total)

        arts = harness.ensure_artifacts(prepared, bake_progress=on_bake, train_progress=on_train)
        for key, t in tasks.items():
            if key[0] == "train":
                bar.update(t, completed=bar.tasks[t].total)  # early stopping ends before the epoch limit
    return arts
