"""PNG charts of a run: per-stage cost per backend, and per-player cost against players."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swishbench.harness.report.run_report import stage_label


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, ax, title: str, path: Path) -> Path:
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the axes: never over a bar
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def stage_bars(result: dict, path: Path) -> Path:
    """Grouped bars: per-player microseconds of each stage, one bar per backend (log scale)."""
    plt = _pyplot()
    backends = result["backends"]
    stages = [s["stage"] for s in backends[0]["stages"] if s["stage"] != "frame"]
    for b in backends[1:]:
        stages += [s["stage"] for s in b["stages"] if s["stage"] not in stages and s["stage"] != "frame"]
    stages.append("frame")
    x = np.arange(len(stages))
    width = 0.8 / len(backends)
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(stages)), 4.2))
    for i, b in enumerate(backends):
        by = {s["stage"]: s["per_player_us"] for s in b["stages"]}
        ax.bar(x + (i - (len(backends) - 1) / 2) * width, [by.get(s, np.nan) for s in stages], width, label=b["name"])
    ax.set_xticks(x, [stage_label(s) for s in stages], rotation=20, ha="right")
    ax.set_yscale("log")
    ax.set_ylabel("per player (us, median)")
    return _save(plt, fig, ax, f"{result['scene']['name']}: {result['scene']['players']} players", path)


def player_sweep(result: dict, path: Path) -> Path | None:
    """Per-player frame cost against player count (log-log), one line per backend, with the
    fitted fixed + marginal cost (a + b P) / P dashed beside the measured points."""
    if "sweep" not in result:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    names = [b["name"] for b in result["sweep"][0]["backends"]]
    fits = {f["backend"]: f for f in result.get("cost_fit", []) if f["stage"] == "frame"}
    for name in names:
        pts = []
        for point in result["sweep"]:
            b = next(b for b in point["backends"] if b["name"] == name)
            frame = next(s for s in b["stages"] if s["stage"] == "frame")
            pts.append((point["players"], frame["per_player_us"]))
        line, = ax.plot(*zip(*pts), marker="o", label=name)
        f = fits.get(name)
        if f is not None:
            xs = np.geomspace(min(p for p, _ in pts), max(p for p, _ in pts), 50)
            ys = (f["fixed_us"] + f["per_player_us"] * xs) / xs
            ax.plot(xs[ys > 0], ys[ys > 0], "--", color=line.get_color(), linewidth=1,
                    label=f"  fit: {f['fixed_us']:.3g} us + {f['per_player_us']:.3g} us x P")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("players")
    ax.set_ylabel("frame per player (us, median)")
    return _save(plt, fig, ax, f"{result['scene']['name']}: cost per player (dashed: fixed + marginal fit)", path)


def write_plots(result: dict, directory: Path) -> list[Path]:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = [stage_bars(result, directory / "stages.png")]
    sweep = player_sweep(result, directory / "players.png")
    return out + ([sweep] if sweep else [])
