"""The learning curve's table, summary and plot (``swishbench learning-curve``)."""

from __future__ import annotations

from pathlib import Path

from rich.table import Table


def _ci(ci) -> str:
    lo, hi = ci or (None, None)
    return f"[{'?' if lo is None else f'{lo:.2f}'}, {'?' if hi is None else f'{hi:.2f}'}]"


def _seconds(s: float | None) -> str:
    """Compact: 42 s, 2.3 min, 1.5 h."""
    if s is None:
        return "-"
    return f"{s:.0f} s" if s < 120 else (f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h")


def _machine(machine: dict) -> str:
    from swishbench.machine import cpu_label

    return f"{cpu_label(machine)}, {machine.get('usable_cores') or machine.get('logical_cores')} cores"


def curve_table(result: dict) -> Table:
    """One row a size, at most 80 columns: the RMSE and its interval, by source, the
    largest error, the PCA floor, the bake's cost here and estimated for the production
    config (K and training time are in the JSON and the summary)."""
    from rich import box

    prod = (result["bake_cost"] or {}).get("production")
    t = Table(title=f"Learning curve: {result['asset']}, {result['test_poses']} test poses ("
                    + ", ".join(f"{v} {k}" for k, v in result["test_by_source"].items()) + "), vertex error in mm",
              box=box.SIMPLE_HEAD, padding=(0, 1), show_edge=False)
    for header in ("poses", "RMSE", "95 %", "anim.", "Sobol", "max", "floor", "bake"):
        t.add_column(header, justify="right", no_wrap=True)
    if prod:
        t.add_column("prod.", justify="right", no_wrap=True)
    for row in result["sizes"]:
        cells = [str(row["poses"]), f"{row['rmse_mm']:.2f}", _ci(row["rmse_ci_mm"])]
        for source in ("animation", "sobol"):
            s = row["by_source"].get(source)
            cells.append(f"{s['rmse_mm']:.2f}" if s else "-")
        cells += [f"{row['max_mm']:.1f}", f"{row['pca_floor_mm']:.2f}", _seconds(row["bake_pose_s"])]
        if prod:
            cells.append(_seconds(row.get("production_bake_pose_s")))
        t.add_row(*cells)
    return t


def summary_lines(result: dict) -> list[str]:
    rows = result["sizes"]
    ks = sorted({r["components"] for r in rows})
    capped = [r["poses"] for r in rows if r["components"] < ks[-1]]
    lines = [f"PCA basis K = {ks[-1]}" + (f" (capped at the poses below {ks[-1]}: {capped})" if capped else "")
             + "; training " + ", ".join(_seconds(sum(r["train_s"]) / len(r["train_s"])) for r in rows)]
    fit = result.get("power_law")
    if fit:
        lines.append(f"power law: RMSE = {fit['a_mm']:.3g} mm x poses^-{fit['b']:.3f}, exponent 95 % "
                     f"{_ci(fit['b_ci'])} (paired bootstrap over the test poses, {fit['resamples']} resamples)")
        budget = fit.get("budget")
        if budget:
            lo, hi = budget["poses_ci"]
            if budget["poses"] is None:
                lines.append(f"{budget['rmse_mm']:g} mm: the fitted curve does not fall to it")
            else:
                where = "beyond the largest size measured: an extrapolation" if budget["beyond_largest_size"] else \
                    "within the sizes measured"
                lines.append(f"{budget['rmse_mm']:g} mm needs about {budget['poses']:.0f} training poses, 95 % "
                             f"[{'?' if lo is None else f'{lo:.0f}'}, {'not reached' if hi is None else f'{hi:.0f}'}]"
                             f" ({where})")
    cost = result["bake_cost"]
    lines.append(f"bake cost here: {cost['seconds']:.3f} s a pose, from {cost['how']}")
    if cost.get("production"):
        prod = cost["production"]
        lines.append(f"production (prod.): {prod['seconds_per_pose']:.3f} s a pose for " + ", ".join(prod["assets"])
                     + f" ({prod['how']})")
    if result["seeds"] > 1:
        spread = [max(r["rmse_seeds_mm"]) - min(r["rmse_seeds_mm"]) for r in result["sizes"]]
        lines.append(f"training seeds: {result['seeds']} a size; largest spread of RMSE between seeds "
                     f"{max(spread):.2f} mm")
    return lines


def curve_plot(result: dict, path: Path) -> Path:
    """Log-log: RMSE with its interval by size, by source, the PCA floor, the power law and
    the budget."""
    import numpy as np

    from swishbench.harness.report.plots import _pyplot

    plt = _pyplot()
    rows = result["sizes"]
    n = np.array([r["poses"] for r in rows], dtype=float)
    rmse = np.array([r["rmse_mm"] for r in rows])
    lo = np.array([r["rmse_ci_mm"][0] for r in rows])
    hi = np.array([r["rmse_ci_mm"][1] for r in rows])
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    ax.errorbar(n, rmse, yerr=[rmse - lo, hi - rmse], fmt="o-", color="k", capsize=3, label="held-out RMSE (95 %)")
    for source, style in (("animation", "s--"), ("sobol", "^--")):
        vals = [r["by_source"].get(source, {}).get("rmse_mm") for r in rows]
        if any(v is not None for v in vals):
            ax.plot(n, [np.nan if v is None else v for v in vals], style, alpha=0.7, label=f"{source} poses")
    ax.plot(n, [r["pca_floor_mm"] for r in rows], ":", color="grey", label="PCA floor (test offsets projected)")
    fit = result.get("power_law")
    if fit:
        grid = np.geomspace(n.min(), n.max() * 2, 50)
        ax.plot(grid, fit["a_mm"] * grid ** -fit["b"], "-", color="tab:red", alpha=0.6,
                label=f"power law, exponent {fit['b']:.2f}")
        if fit.get("budget"):
            ax.axhline(fit["budget"]["rmse_mm"], color="tab:green", lw=1, label=f"budget {fit['budget']['rmse_mm']:g} mm")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training poses")
    ax.set_ylabel("vertex RMSE (mm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"Learning curve: {result['asset']}, {result['test_poses']} test poses")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def markdown_table(result: dict) -> str:
    """The curve as a Markdown table, with the fit and the machine (the manual's figure of
    record is generated so from the result file)."""
    lines = ["| training poses | RMSE mm [95 %] | animation | Sobol | max mm | PCA floor mm | bake here |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for row in result["sizes"]:
        src = {s: (row["by_source"].get(s) or {}).get("rmse_mm") for s in ("animation", "sobol")}
        lines.append(f"| {row['poses']} | {row['rmse_mm']:.2f} {_ci(row['rmse_ci_mm'])} | "
                     + " | ".join("-" if v is None else f"{v:.2f}" for v in src.values())
                     + f" | {row['max_mm']:.1f} | {row['pca_floor_mm']:.2f} | {_seconds(row['bake_pose_s'])} |")
    fit = result.get("power_law")
    notes = [f"{result['test_poses']} test poses (" + ", ".join(f"{v} {k}" for k, v in result["test_by_source"].items())
             + f"); {_machine(result['machine'])}, commit `{str(result['machine'].get('git', {}).get('commit'))[:10]}`, "
             + f"{result['date'][:10]}; the whole curve {_seconds(result['wall_s'])}."]
    if fit:
        notes.append(f"Power law: RMSE = {fit['a_mm']:.3g} mm x poses^-{fit['b']:.3f}, exponent 95 % {_ci(fit['b_ci'])}.")
        budget = fit.get("budget")
        if budget and budget["poses"] is not None:
            lo, hi = budget["poses_ci"]
            notes.append(f"{budget['rmse_mm']:g} mm: about {budget['poses']:.0f} training poses, 95 % "
                         f"[{'?' if lo is None else f'{lo:.0f}'}, {'not reached' if hi is None else f'{hi:.0f}'}]"
                         + (" (an extrapolation past the largest size)." if budget["beyond_largest_size"] else "."))
    return "\n".join(lines) + "\n\n" + " ".join(notes)


def active_table(result: dict) -> Table:
    """One row a round: each arm's poses and held-out RMSE, the difference with its paired
    interval, and the Sobol test poses' RMSE (where blind sampling should do worst)."""
    from rich import box

    t = Table(title=f"Active (a) against Sobol (S) poses: {result['asset']}, {result['test_poses']} test poses, "
                    "vertex RMSE in mm", box=box.SIMPLE_HEAD, padding=(0, 1), show_edge=False)
    for header in ("round", "poses a/S", "active", "Sobol", "a - S", "95 %", "Sobol test a/S"):
        t.add_column(header, justify="right", no_wrap=True)
    for row in result["rounds"]:
        a, s, d = row["active"], row["sobol"], row["difference"]
        src = [(x["by_source"].get("sobol") or {}).get("rmse_mm") for x in (a, s)]
        t.add_row(str(row["round"]), f"{a['poses']}/{s['poses']}", f"{a['rmse_mm']:.2f}", f"{s['rmse_mm']:.2f}",
                  f"{d['mm']:+.2f}", _ci(d["ci_mm"]), "/".join("-" if v is None else f"{v:.2f}" for v in src))
    return t


def active_summary(result: dict) -> list[str]:
    last = result["rounds"][-1]
    d = last["difference"]
    lo, hi = d["ci_mm"]
    verdict = ("active poses win" if hi < 0 else "Sobol poses win" if lo > 0 else "no difference the test set resolves")
    spread = max(max(r[arm]["rmse_seeds_mm"]) - min(r[arm]["rmse_seeds_mm"]) for r in result["rounds"]
                 for arm in ("active", "sobol"))
    st = result["settings"]
    return [f"after {st['rounds']} rounds of {st['batch']} poses: active {last['active']['rmse_mm']:.2f} mm, Sobol "
            f"{last['sobol']['rmse_mm']:.2f} mm, difference {d['mm']:+.2f} mm {_ci(d['ci_mm'])}: {verdict}",
            f"ensemble of {st['members']} scoring {st['candidates']} candidates a pick; each figure the mean error of "
            f"{st['eval_seeds']} trainings (largest spread between their RMSEs {spread:.2f} mm)"]


def active_markdown(result: dict) -> str:
    lines = ["| round | poses (active / Sobol) | active RMSE mm | Sobol RMSE mm | active - Sobol [95 %] | Sobol test poses: active / Sobol |",
             "|---:|---:|---:|---:|---:|---:|"]
    for row in result["rounds"]:
        a, s, d = row["active"], row["sobol"], row["difference"]
        src = [(x["by_source"].get("sobol") or {}).get("rmse_mm") for x in (a, s)]
        lines.append(f"| {row['round']} | {a['poses']} / {s['poses']} | {a['rmse_mm']:.2f} {_ci(a['rmse_ci_mm'])} | "
                     f"{s['rmse_mm']:.2f} {_ci(s['rmse_ci_mm'])} | {d['mm']:+.2f} {_ci(d['ci_mm'])} | "
                     + " / ".join("-" if v is None else f"{v:.2f}" for v in src) + " |")
    note = (f"{result['test_poses']} test poses; {_machine(result['machine'])}, commit "
            f"`{str(result['machine'].get('git', {}).get('commit'))[:10]}`, {result['date'][:10]}; "
            f"{_seconds(result['wall_s'])} in all. " + " ".join(f"{line[0].upper()}{line[1:]}." for line in active_summary(result)))
    return "\n".join(lines) + "\n\n" + note


def active_plot(result: dict, path: Path) -> Path:
    from swishbench.harness.report.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    for arm, style in (("active", "o-"), ("sobol", "s--")):
        n = [r[arm]["poses"] for r in result["rounds"]]
        y = [r[arm]["rmse_mm"] for r in result["rounds"]]
        lo = [r[arm]["rmse_ci_mm"][0] for r in result["rounds"]]
        hi = [r[arm]["rmse_ci_mm"][1] for r in result["rounds"]]
        ax.errorbar(n, y, yerr=[[a - b for a, b in zip(y, lo)], [b - a for a, b in zip(y, hi)]], fmt=style, capsize=3,
                    label=f"{arm} poses (95 %)")
    ax.set_xlabel("training poses")
    ax.set_ylabel("held-out vertex RMSE (mm)")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"Active against Sobol poses: {result['asset']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
