"""The results site: its HTML and data (any machine), and its pages drawn in headless Chromium (where installed)."""

from __future__ import annotations

import hashlib
import html
import json
import re
import shutil
import subprocess
import sys
import time
from datetime import UTC, datetime, timedelta
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from swishbench.errors import SwishbenchError
from swishbench.harness.history.publish import publish
from swishbench.harness.history.store import Figure, Record, Store, machine_key

pytest.importorskip("plotly")

MACHINES = [
    {"cpu": "AMD EPYC 9654 96-Core Processor", "usable_cores": 16,
     "cpu_id": {"vendor": "AuthenticAMD", "family": 25, "model": 17, "simd": "avx512f"}},
    {"cpu": "Intel(R) Xeon(R) Platinum 8480+", "usable_cores": 32,
     "cpu_id": {"vendor": "GenuineIntel", "family": 6, "model": 143, "simd": "avx512f"},
     "gpu": [{"name": "NVIDIA H100 80GB HBM3", "driver": "550.54.15"}]},
]
KEYS = [machine_key(m)[0] for m in MACHINES]  # sorted: the first is the page's default
COLUMNS = ("numba", "torch-cuda")
STAGES = {"inference": 180.0, "deform": 420.0, "frame": 650.0}
PLAYERS = 4
STEP_AT = 6  # the planted +15 %: machine 0, numba, deform, from this commit on
PLOTS = 6  # inference, deform, frame, the run's common factor, vertex_rmse_mm, normal_mean_deg
TRACES = (PLOTS - 1) * len(COLUMNS) + 1  # per machine: the common factor is one trace


def sha(i: int) -> str:
    return hashlib.sha1(f"commit {i}".encode()).hexdigest()


def build_store(path: Path, commits: int = 12, runs: int = 3, seed: int = 0) -> Store:
    """Records as a run result's ingest makes them (per-step medians of `PLAYERS` players, each
    with its interval, and each column's accuracy), on two machines, with one planted step."""
    rng = np.random.default_rng(seed)
    store = Store(path)
    store.db.execute("PRAGMA synchronous = OFF")  # a throwaway store: no fsync per record
    t0 = datetime(2025, 1, 6, tzinfo=UTC)
    for i in range(commits):
        when = (t0 + timedelta(hours=7 * i)).isoformat()
        for m, machine in enumerate(MACHINES):
            for run in range(runs):
                figures = []
                for c, column in enumerate(COLUMNS):
                    for stage, base in STAGES.items():
                        planted = 1.15 if (m, column, stage) == (0, "numba", "deform") and i >= STEP_AT else 1.0
                        med = base * (1 + c) * (1.3 if m else 1.0) * planted * PLAYERS * rng.lognormal(0, 0.01)
                        figures.append(Figure(column, stage, "median_us", "us", med, 0.98 * med, 1.02 * med,
                                              PLAYERS, 200))
                    rmse = 0.8 + 0.1 * c + rng.normal(0, 0.005)
                    figures.append(Figure(column, "accuracy", "vertex_rmse_mm", "mm", rmse, rmse - 0.02, rmse + 0.02))
                    figures.append(Figure(column, "accuracy", "normal_mean_deg", "deg", 1.2 + rng.normal(0, 0.01)))
                store.add(Record(kind="run", content_sha256=hashlib.sha256(f"{i} {m} {run}".encode()).hexdigest(),
                                 machine=machine, figures=figures, schema="swishbench.run/2",
                                 source=f"runs/{sha(i)[:7]}-{m}-{run}.json", created=when, git_commit=sha(i),
                                 dirty=False, commit_time=when, scene="cape_walk", scene_hash="ab12cd34ef56ab78"))
    store.add(Record(kind="gate", content_sha256="f" * 64, machine=MACHINES[0], git_commit=sha(commits - 1),
                     dirty=False, commit_time=when, scene="cape_walk", status="failed",
                     reason="exit 3: worker <lost> & gone"))
    return store


def page_data(page: Path) -> dict:
    m = re.search(r'<script type="application/json" id="swishbench-data">(.*?)</script>', page.read_text(), re.DOTALL)
    return json.loads(m.group(1))


def test_publish_writes_the_site(tmp_path):
    out = tmp_path / "site"
    with build_store(tmp_path / "store.sqlite") as store:
        paths = publish(store, out)
    assert [p.name for p in paths] == ["plotly.min.js", "index.html", "scene-cape_walk.html"]
    assert (out / "plotly.min.js").stat().st_size > 1_000_000
    assert not list(out.glob(".*.tmp")), "a temporary file left behind"

    index = (out / "index.html").read_text()
    assert 'href="scene-cape_walk.html"' in index
    for key in KEYS:
        assert html.escape(key) in index
    assert "<td>37</td><td>1</td>" in index and "<td>36</td><td>0</td>" in index  # records, failed
    assert "worker &lt;lost&gt; &amp; gone" in index and "<lost>" not in index
    assert sha(11)[:7] in index

    page = (out / "scene-cape_walk.html").read_text()
    assert '<script src="plotly.min.js"></script>' in page
    assert not re.search(r'src="(https?:)?//', page) and "cdn.plot.ly" not in page  # nothing from the network
    assert re.findall(r'<option value="\d+">(.*?)</option>', page) == [html.escape(k) for k in KEYS]

    data = page_data(out / "scene-cape_walk.html")
    assert data["machines"] == KEYS
    labels = [sha(i)[:7] for i in range(12)]
    for m, figures in enumerate(data["figures"]):
        assert [f["section"] for f in figures] == ["speed"] * 4 + ["accuracy"] * 2
        assert [f["figure"]["layout"]["title"]["text"] for f in figures] == [
            *STAGES, "common factor (what moved every stage of a run at once)", "vertex_rmse_mm", "normal_mean_deg"]
        traces = [t for f in figures for t in f["figure"]["data"]]
        assert len(traces) == TRACES
        assert {t["meta"] for t in traces} == {KEYS[m]}, "one machine's page shows another's traces"
        for k, f in enumerate(figures):
            assert f["figure"]["layout"]["xaxis"]["categoryarray"] == labels
            assert [t["name"] for t in f["figure"]["data"]] == (["every column"] if k == 3 else list(COLUMNS))
        frame = figures[2]["figure"]["data"][0]
        assert frame["x"][:3] == [labels[0]] * 3  # three records of the first commit
        assert 600 < frame["y"][0] / (1.3 if m else 1.0) < 700  # per player, not the 4 players' median
        assert "array" in frame["error_y"] and "error_y" not in figures[5]["figure"]["data"][0]

    deform = data["figures"][0][1]["figure"]["layout"]
    assert [s["x0"] for s in deform["shapes"]] == [labels[STEP_AT]]
    note = deform["annotations"][0]["text"]
    ratio, lo, hi = map(float, re.fullmatch(r"numba: ×([\d.]+) \[([\d.]+), ([\d.]+)\]", note).groups())
    assert 1.12 < ratio < 1.18 and lo < 1.15 < hi
    others = [f for m, figures in enumerate(data["figures"]) for k, f in enumerate(figures) if (m, k) != (0, 1)]
    assert not [f["figure"]["layout"]["title"]["text"] for f in others if f["figure"]["layout"].get("shapes")]


def test_user_strings_are_escaped(tmp_path):
    evil = '</script><img src=x onerror="alert(1)">&'
    with Store(tmp_path / "store.sqlite") as store:
        store.add(Record(kind="run", content_sha256="a" * 64, machine=MACHINES[0], git_commit=sha(0), dirty=False,
                         scene=evil, figures=[Figure(evil, "frame", "median_us", "us", 100.0, players=1)]))
        paths = publish(store, tmp_path / "site")
    page = paths[2].read_text()
    assert paths[2].name == "scene-script-img-src-x-onerror-alert-1.html"
    assert page.count("</script>") == 4 and "<img" not in page  # the page's own four script elements
    assert page_data(paths[2])["figures"][0][0]["figure"]["data"][0]["name"] == evil
    assert "&lt;/script&gt;&lt;img" in paths[1].read_text()


def test_publish_without_plotly(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "plotly.graph_objects", None)  # its import now raises ImportError
    with Store(tmp_path / "store.sqlite") as store, pytest.raises(SwishbenchError, match="pip install plotly"):
        publish(store, tmp_path / "site")


def test_unknown_scene(tmp_path):
    with build_store(tmp_path / "store.sqlite", commits=2, runs=1) as store, pytest.raises(SwishbenchError):
        publish(store, tmp_path / "site", scene="no such scene")


# --- in a real browser ---------------------------------------------------------------------------------------------

def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    pytest.skip("no headless Chromium here: apt-get install chromium")


class _Status(HTMLParser):
    def __init__(self):
        super().__init__()
        self.attrs: dict | None = None

    def handle_starttag(self, tag, attrs):
        if dict(attrs).get("id") == "swishbench-status":
            self.attrs = dict(attrs)


def load(page: Path, tmp_path: Path, *extra: str) -> tuple[dict | None, str, float]:
    """(status attributes, stderr, seconds) of ``page`` loaded in headless Chromium (the DOM
    dumped, or ``extra``'s action instead)."""
    profile = tmp_path / f"chromium-profile-{len(list(tmp_path.glob('chromium-profile-*')))}"
    cmd = [chromium(), "--headless=new", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
           "--enable-logging=stderr", "--v=0", f"--user-data-dir={profile}", *(extra or ["--dump-dom"]),
           page.as_uri()]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=120)
    seconds = time.perf_counter() - t0
    parser = _Status()
    parser.feed(r.stdout)
    return parser.attrs, r.stderr, seconds


def console_errors(stderr: str) -> list[str]:
    # Chromium logs every console message at INFO ("INFO:CONSOLE"), whatever its level: an
    # error shows as "Uncaught ..." or in the message itself (the page also copies
    # console.error into data-errors)
    return [line for line in stderr.splitlines()
            if "CONSOLE" in line and re.search(r"uncaught|error", line, re.IGNORECASE)]


SWITCH = """<script>
var chosen = setInterval(function () {
  if (document.getElementById('swishbench-status').getAttribute('data-state') !== 'ready') return;
  clearInterval(chosen);
  var select = document.getElementById('machine');
  select.value = '1';
  select.dispatchEvent(new Event('change'));
}, 20);
</script>
"""


def test_scene_page_draws_in_chromium(tmp_path):
    chromium()
    with build_store(tmp_path / "store.sqlite") as store:
        publish(store, tmp_path / "site")
    page = tmp_path / "site" / "scene-cape_walk.html"
    status, stderr, seconds = load(page, tmp_path)
    assert status is not None, stderr[-3000:]
    assert status.get("data-errors") == "" and not console_errors(stderr), (status, console_errors(stderr))
    assert status.get("data-state") == "ready", status
    assert status["data-machine"] == KEYS[0]
    assert int(status["data-traces"]) == TRACES and int(status["data-plots"]) == PLOTS
    _, stderr, _ = load(tmp_path / "site" / "index.html", tmp_path)  # no script: it only has to load
    assert not console_errors(stderr)

    # choosing the other machine draws its plots alone: a copy of the page that chooses it once drawn
    switch = page.with_name("switch.html")
    switch.write_text(page.read_text().replace("</body>", SWITCH + "</body>"))
    status, stderr, _ = load(switch, tmp_path)
    assert status.get("data-errors") == "" and not console_errors(stderr), (status, console_errors(stderr))
    assert status["data-machine"] == KEYS[1] and status.get("data-state") == "ready", status
    assert int(status["data-traces"]) == TRACES and int(status["data-plots"]) == PLOTS

    shot = tmp_path / "scene.png"
    _, stderr, _ = load(page, tmp_path, f"--screenshot={shot}", "--window-size=1400,2000")
    print(f"\nscene page drawn in {seconds:.2f} s (Chromium wall time); screenshot: {shot}")
    assert shot.is_file() and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", stderr[-3000:]
    assert shot.stat().st_size > 50_000  # a blank 1400 x 2000 page compresses to a few kB


def test_large_store_page_loads(tmp_path):
    chromium()
    t0 = time.perf_counter()
    with build_store(tmp_path / "store.sqlite", commits=50, runs=10) as store:  # 50 x 10 x 2 machines
        assert store.count() == 1001  # and the failed gate
        built = time.perf_counter() - t0
        paths = publish(store, tmp_path / "site")
    published = time.perf_counter() - t0 - built
    page = paths[2]
    status, stderr, seconds = load(page, tmp_path)
    print(f"\n1000 records (10,000 figures): store {built:.2f} s, publish {published:.2f} s, page "
          f"{page.stat().st_size / 1e6:.2f} MB, Chromium --dump-dom {seconds:.2f} s wall "
          f"(in-page drawn at {status and status.get('data-ms')} ms); target 3 s, asserted <= 10 s")
    assert status is not None and status.get("data-state") == "ready", (status, stderr[-3000:])
    assert status.get("data-errors") == "" and not console_errors(stderr)
    assert int(status["data-traces"]) == TRACES
    assert seconds <= 10.0
