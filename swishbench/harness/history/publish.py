"""The store as a static site: an index of scenes and one page of plots per scene.

No server: the pages open from disk (``file://``), with plotly.js written beside them, never
fetched from a CDN, so a site published on an offline runner or kept as a CI artifact still
draws. A scene page has one plot per step (speed first, then the accuracy figures, then any
other figure such as a gate's ratios), one trace per series (a column on one machine: a
series never mixes machines, see series.py), and a machine selector that draws only that
machine's plots: each machine has its own commit order, and drawing one machine at a time
keeps a large store's page quick. The steps :func:`~.steps.detect` finds, relative to each
run's common factor (a plot of its own: :func:`~.series.common_factor`), are marked at the
first commit after them, with their ratio and interval. Once drawn, a page says what it drew
in ``#swishbench-status`` (traces and plots counted from the DOM, and any script error), so a
headless browser can check it (tests/test_history_publish.py).
"""

from __future__ import annotations

import html
import json
import os
import re
import tempfile
from collections import defaultdict
from pathlib import Path
from string import Template

from swishbench.errors import SwishbenchError
from swishbench.harness.history.series import COMMON_STEP, Series, common_factor, load_series
from swishbench.harness.history.steps import detect
from swishbench.harness.history.store import Record, Store

PLOTLY_JS = "plotly.min.js"
SECTIONS = {"speed": "Speed", "accuracy": "Accuracy", "other": "Other figures"}


def publish(store: Store, out_dir: Path, scene: str | None = None) -> list[Path]:
    """Write the site of ``store`` into ``out_dir`` (of ``scene`` alone where given: its index
    then lists that scene only): the paths written (plotly.js, index.html, the scene pages)."""
    try:  # plotly is optional: only publishing needs it
        import plotly.graph_objects as go
        import plotly.io as pio
        from plotly.offline import get_plotlyjs
    except ImportError:
        raise SwishbenchError("publishing the results site needs plotly: pip install plotly") from None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    records = store.records(scene=scene)
    if scene is not None and not records:
        raise SwishbenchError(f"{store.path}: no records of scene {scene!r}")
    series, _ = load_series(store, scene=scene)
    by_scene: dict[str, list[Record]] = defaultdict(list)
    for r in records:
        by_scene[r.scene or "?"].append(r)  # load_series names a record without a scene "?"
    slugs = _slugs(list(by_scene))
    labels = _short_labels([_commit(r) for r in records])
    template = pio.templates["plotly_white"].to_plotly_json()
    written = [_write(out_dir / PLOTLY_JS, get_plotlyjs()),
               _write(out_dir / "index.html", _index(by_scene, slugs, labels))]
    for name, recs in by_scene.items():
        page = _scene_page(go, name, recs, [s for s in series if s.scene == name], labels, template)
        written.append(_write(out_dir / f"scene-{slugs[name]}.html", page))
    return written


def _write(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically: a reader (or a browser reloading) never sees half a page."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def _commit(r: Record) -> str:
    return r.git_commit or f"record {r.id}"  # as Series.by_commit names a record without a commit


def _short_labels(commits: list[str]) -> dict[str, str]:
    """Each commit's short sha: 7 hex digits, more where two commits of the store share them."""
    shas = sorted({c for c in commits if re.fullmatch(r"[0-9a-f]{8,}", c)})
    n = 7
    while n < 40 and len({c[:n] for c in shas}) < len(shas):
        n += 1
    return {c: (c[:n] if c in shas else c) for c in commits}


def _slugs(scenes: list[str]) -> dict[str, str]:
    """A file name for each scene; two names that clean to one slug are told apart by number."""
    out: dict[str, str] = {}
    for name in scenes:
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.") or "scene"
        base, k = slug, 2
        while slug in out.values():
            slug, k = f"{base}-{k}", k + 1
        out[name] = slug
    return out


def _group(s: Series) -> tuple[str, str, str]:
    """(section, plot title, y title) of a series: its plot holds the series of one step and metric in one unit."""
    if s.step == COMMON_STEP:
        return "speed", "common factor (what moved every stage of a run at once)", "× each series' median"
    if s.step == "accuracy":
        return "accuracy", s.metric, s.unit
    if s.unit == "us":
        title = s.step if s.metric == "median_us" else f"{s.step} · {s.metric}"
        return "speed", title, "µs per player" if s.per_player() else "µs"
    return "other", f"{s.step} · {s.metric}", s.unit


def _steps(series: list[Series], labels: dict[str, str]) -> tuple[dict[int, list], list[Series]]:
    """Each series' steps (by ``id``), searched relative to its run's common factor
    (:func:`~.series.common_factor`) on what its plot shows (per player where it is), and
    the factors as series of their own (their steps included)."""
    relative, factors = common_factor(series)
    found = {}
    for s, rel in [*zip(series, relative), *zip(factors, factors)]:
        scale = (lambda p: p.players or 1) if s.per_player() else (lambda p: 1)
        by_commit: dict[str, list[float]] = {}
        for p in rel.points:
            if p.value > 0:
                by_commit.setdefault(labels[p.commit or f"record {p.record_id}"], []).append(p.value / scale(p))
        found[id(s)] = detect(list(by_commit), list(by_commit.values()))
    return found, factors


def _figure(go, title: str, ytitle: str, series: list[Series], order: list[str], labels: dict[str, str],
            colors: dict[str, str], versions: int, steps: dict[int, list]):
    fig = go.Figure(layout={"template": go.layout.Template()})  # the page carries the template once
    shapes, notes = [], []
    for s in series:
        per_player = s.per_player()
        scale = [(p.players or 1) if per_player else 1 for p in s.points]
        y = [p.value / d for p, d in zip(s.points, scale)]
        lo = [None if p.lo is None else p.lo / d for p, d in zip(s.points, scale)]
        hi = [None if p.hi is None else p.hi / d for p, d in zip(s.points, scale)]
        x = [labels[p.commit or f"record {p.record_id}"] for p in s.points]
        text = [f"{v:.4g} {ytitle}" + (f", interval [{a:.4g}, {b:.4g}]" if a is not None and b is not None else "")
                for v, a, b in zip(y, lo, hi)]
        name = s.column + (f" [scene {s.scene_hash}]" if versions > 1 else "")
        color = colors[s.column]
        errors = None
        if any(a is not None and b is not None for a, b in zip(lo, hi)):
            errors = {"type": "data", "symmetric": False, "thickness": 1, "width": 2, "color": color,
                      "array": [None if b is None else b - v for v, b in zip(y, hi)],
                      "arrayminus": [None if a is None else v - a for v, a in zip(y, lo)]}
        fig.add_trace(go.Scatter(
            x=x, y=y, name=name, meta=s.machine, legendgroup=s.column, error_y=errors,
            # one line through the commits where each has one record; markers alone where several stack
            mode="lines+markers" if len(set(x)) == len(x) else "markers",
            marker={"color": color, "size": 5}, line={"color": color, "width": 1.5},
            customdata=[[p.commit or "", p.when or "", t] for p, t in zip(s.points, text)],
            # user strings reach the hover through data fields only, never the template itself
            hovertemplate="<b>%{fullData.name}</b><br>commit %{customdata[0]}<br>%{customdata[1]}<br>"
                          "%{meta}<br>%{customdata[2]}<extra></extra>"))
        for st in steps[id(s)]:
            shapes.append({"type": "line", "xref": "x", "yref": "paper", "x0": st.commit, "x1": st.commit,
                           "y0": 0, "y1": 1, "line": {"color": color, "width": 1.5, "dash": "dot"}})
            notes.append({"x": st.commit, "xref": "x", "y": 1, "yref": "paper", "yanchor": "bottom",
                          "showarrow": False, "yshift": 4 + 16 * len(notes), "font": {"color": color, "size": 11},
                          "text": f"{name}: ×{st.ratio:.3f} [{st.lo:.3f}, {st.hi:.3f}]"})
    fig.update_layout(title={"text": title, "x": 0, "xanchor": "left"}, height=380, hovermode="closest",
                      margin={"l": 60, "r": 20, "b": 60, "t": 50 + 16 * len(notes)}, shapes=shapes,
                      annotations=notes, yaxis={"title": ytitle},
                      xaxis={"type": "category", "categoryorder": "array", "categoryarray": order,
                             "title": "commit"})
    return fig


def _scene_page(go, name: str, records: list[Record], series: list[Series], labels: dict[str, str],
                template: dict) -> str:
    from plotly.colors import qualitative

    steps, factors = _steps(series, labels)
    series = series + factors
    machines = sorted({s.machine for s in series})
    palette = qualitative.Plotly
    colors = {c: palette[i % len(palette)] for i, c in enumerate(sorted({s.column for s in series}))}
    versions = len({s.scene_hash for s in series})
    rank: dict[str, int] = {}
    for r in records:  # the store's commit order (commit time), for every plot of the page
        rank.setdefault(labels[_commit(r)], len(rank))
    figures = []
    for m in machines:
        groups: dict[tuple, list[Series]] = defaultdict(list)
        for s in series:
            if s.machine == m:
                groups[_group(s)].append(s)
        entries = []
        for (section, title, ytitle), ss in sorted(groups.items(), key=lambda kv: list(SECTIONS).index(kv[0][0])):
            order = sorted({labels[p.commit or f"record {p.record_id}"] for s in ss for p in s.points}, key=rank.get)
            fig = _figure(go, title, ytitle, ss, order, labels, colors, versions, steps)
            entries.append(f'{{"section": {json.dumps(section)}, "figure": {fig.to_json()}}}')
        figures.append("[" + ", ".join(entries) + "]")
    data = (f'{{"machines": {json.dumps(machines)}, "sections": {json.dumps(SECTIONS)}, '
            f'"template": {json.dumps(template)}, "figures": [{", ".join(figures)}]}}')
    options = "".join(f'<option value="{i}">{html.escape(m)}</option>' for i, m in enumerate(machines))
    note = (f"<p>The scene file changed: {versions} versions, each its own series (named by the scene's hash).</p>"
            if versions > 1 else "")
    return _SCENE.substitute(
        title=html.escape(name), options=options, note=note, plotly=PLOTLY_JS, records=len(records),
        # inside <script>, a "</script>" in a string would end the element: JSON's \u003c spelling never does
        data=data.replace("<", "\\u003c"))


def _index(by_scene: dict[str, list[Record]], slugs: dict[str, str], labels: dict[str, str]) -> str:
    e = html.escape
    parts = []
    for name, recs in by_scene.items():
        rows = []
        for m in sorted({r.machine_key for r in recs}):
            mine = [r for r in recs if r.machine_key == m]
            last = next((r for r in reversed(mine) if r.git_commit), None)
            rows.append(f"<tr><td>{e(m)}</td><td>{len(mine)}</td>"
                        f"<td>{sum(r.status != 'ok' for r in mine)}</td><td>{sum(bool(r.dirty) for r in mine)}</td>"
                        f"<td>{e(labels[last.git_commit]) if last else '-'}</td>"
                        f"<td>{e((last.commit_time or last.created or '') if last else '')}</td></tr>")
        parts.append(f'<h2><a href="scene-{e(slugs[name])}.html">{e(name)}</a></h2>\n<table><tr><th>machine</th>'
                     "<th>records</th><th>failed</th><th>dirty (not plotted)</th><th>last commit</th><th>date</th>"
                     "</tr>\n" + "\n".join(rows) + "</table>")
    failed = [r for recs in by_scene.values() for r in recs if r.status != "ok"]
    rows = [f"<tr><td>{e(r.scene or '?')}</td><td>{e(r.kind)}</td><td>{e(r.machine_key)}</td>"
            f"<td>{e(labels[_commit(r)])}</td><td>{e(r.source or '')}</td>"
            f"<td>{e(r.reason or 'no reason given')}</td></tr>"
            for r in failed]
    failed_html = ("<table><tr><th>scene</th><th>kind</th><th>machine</th><th>commit</th><th>source</th>"
                   "<th>reason</th></tr>\n" + "\n".join(rows) + "</table>") if rows else "<p>None.</p>"
    return _INDEX.substitute(scenes="\n".join(parts) or "<p>No records.</p>", failed=failed_html)


_STYLE = """<style>
body { font: 14px system-ui, sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin-bottom: 1em; }
td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: left; }
.plot { max-width: 1300px; margin-bottom: 1em; } select { font: inherit; max-width: 90vw; }
</style>"""

_INDEX = Template("""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>swishbench results</title>""" + _STYLE + """</head>
<body><h1>swishbench results</h1>
$scenes
<h2 id="failed">Failed records</h2>
$failed
</body></html>
""")

# The status element is in place before any script runs, so an error anywhere (plotly.js not
# loading included: a resource's error reaches only a capturing listener) lands in data-errors.
_SCENE = Template("""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>$title: swishbench results</title>""" + _STYLE + """</head>
<body>
<div id="swishbench-status" data-state="loading" data-errors=""></div>
<script>
var swishbenchErrors = [];
function swishbenchFail(msg) {
  swishbenchErrors.push(String(msg));
  document.getElementById('swishbench-status').setAttribute('data-errors', swishbenchErrors.join(' | '));
}
window.addEventListener('error', function (e) {
  var t = e.target;
  swishbenchFail(t && t !== window && (t.src || t.href) ? 'cannot load ' + (t.src || t.href) : (e.message || 'error'));
}, true);
window.addEventListener('unhandledrejection', function (e) {
  swishbenchFail('unhandled rejection: ' + ((e.reason && e.reason.message) || e.reason));
});
var consoleError = console.error;
console.error = function () {
  swishbenchFail(Array.prototype.join.call(arguments, ' '));
  consoleError.apply(console, arguments);
};
</script>
<p><a href="index.html">All scenes</a></p>
<h1>$title</h1>
<p>$records records. Machine: <select id="machine">$options</select></p>
$note
<div id="plots"></div>
<script src="$plotly"></script>
<script type="application/json" id="swishbench-data">$data</script>
<script>
(function () {
  var page = JSON.parse(document.getElementById('swishbench-data').textContent);
  var status = document.getElementById('swishbench-status');
  var select = document.getElementById('machine');
  var box = document.getElementById('plots');
  var shown = 0;  // the latest draw: a quick second choice must not be reported by the first's
  function show(m) {
    var draw = ++shown;
    status.setAttribute('data-state', 'drawing');
    box.querySelectorAll('.js-plotly-plot').forEach(function (d) { Plotly.purge(d); });
    box.replaceChildren();
    var draws = [], section = null;
    (page.figures[m] || []).forEach(function (f) {
      if (f.section !== section) {
        section = f.section;
        var h = document.createElement('h2');
        h.textContent = page.sections[section];
        box.appendChild(h);
      }
      var div = document.createElement('div');
      div.className = 'plot';
      box.appendChild(div);
      f.figure.layout.template = page.template;
      draws.push(Plotly.newPlot(div, f.figure.data, f.figure.layout, {responsive: true, displaylogo: false}));
    });
    return Promise.all(draws).then(function () {
      if (draw !== shown) return;
      // counted from what was drawn, not from the data: a trace plotly dropped shows here
      status.setAttribute('data-machine', page.machines[m] || '');
      status.setAttribute('data-plots', String(box.querySelectorAll('.js-plotly-plot').length));
      status.setAttribute('data-traces', String(box.querySelectorAll('.scatterlayer .trace').length));
      status.setAttribute('data-ms', String(Math.round(performance.now())));
      status.setAttribute('data-state', 'ready');
    });
  }
  select.addEventListener('change', function () { show(Number(select.value)).catch(swishbenchFail); });
  show(Number(select.value) || 0).catch(swishbenchFail);
})();
</script>
</body></html>
""")
