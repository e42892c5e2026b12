"""Stage placement: run each runtime stage on its own backend and device.

Swish ran inference on the CPU and the rest on the GPU. A placement maps each stage to
``"backend:device"``; consecutive stages on one placement share a runtime, and where a
stage's input lives on another placement it is copied across as its own step of the
frame ("transfer weights numba:cpu -> torch:cuda"), so the harness measures it.

With ``overlap`` a mixed runtime runs Swish's frame as a game engine does: the frame's
device work (the transfer of the previous inference's pose and weights, then each device
part's frame, one graph replay) is issued first and runs asynchronously while the host
part infers the pose just set. The device outputs are therefore one frame late: after
``set_rotations(R_k); frame()`` positions, normals and textures are those of ``R_(k-1)``
(of ``R_k`` itself on the first frame, which fills the pipeline).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from swishbench.backends.base import DYNAMICS, RUNTIME_STAGES, Layout, Runtime
from swishbench.backends.registry import get_backend
from swishbench.errors import SwishbenchError

# What each stage reads that another stage (or the host) produced. The dynamics stage runs
# on inference's placement (it adds its residual to the weights inference just wrote, and
# keeps its players' state there), so the weights leave that part after it.
STAGE_INPUTS = {"inference": (), DYNAMICS: (), "deform": ("weights",), "select": ("weights",), "unpack": ("index",)}
PRODUCER = {"weights": "inference", "index": "select", "state": DYNAMICS}


def parse_placement(text: str) -> tuple[str, str]:
    backend, _, device = text.partition(":")
    if not backend or not device:
        raise SwishbenchError(f"placement '{text}': expected 'backend:device', e.g. 'numba:cpu' or 'torch:cuda'")
    return backend, device


class MixedRuntime(Runtime):
    """Runtimes on several placements, with measured transfers between them."""

    def __init__(self, model, placement: Mapping[str, str], dtypes: Mapping[str, str], players: int,
                 drama: float = 1.0, decay: float = 0.0, options: Mapping | None = None,
                 layout: Layout | None = None, overlap: bool = False):
        missing = [s for s in RUNTIME_STAGES if s not in placement]
        if missing:
            raise SwishbenchError(f"placement: no backend:device for stage(s) {', '.join(missing)}")
        first = parse_placement(placement["inference"])
        super().__init__(get_backend(first[0]), model, first[1], dtypes[placement["inference"]], players,
                         drama=drama, decay=decay, options=options, layout=layout)
        self.placement = {**placement, DYNAMICS: placement["inference"]}
        self.parts: dict[str, Runtime] = {}
        lay = self.layout
        for where in dict.fromkeys(self.placement[s] for s in lay.stages):
            backend, device = parse_placement(where)
            stages = tuple(s for s in lay.stages if self.placement[s] == where)
            dynamic = (lay.dynamic, lay.dynamic_start) if DYNAMICS in stages else (0, 0)
            part_layout = Layout(players, lay.mesh, lay.normals, stages, *dynamic)
            part = get_backend(backend).runtime(model, device, dtypes[where], players, drama=drama, decay=decay,
                                                options=backend_options(options, backend), layout=part_layout)
            self.parts[where] = part
            for a in part.allocations.entries:
                self.allocations.record(f"{a.name} [{where}]", a.single_bytes, a.count, a.stage)
        self.overlap = bool(overlap)
        if self.overlap:
            self._init_overlap()

    def _part(self, stage: str) -> Runtime:
        return self.parts[self.placement[stage]]

    # -- overlap: the device frame N under the host inference of N+1 ---------------------
    def _init_overlap(self):
        """Check that the placement can overlap (inference alone on a host part) and hold the
        two poses in flight: the one just set, and the one the host's weights belong to."""
        host_at = self.placement["inference"]
        others = [s for s in self.layout.stages if s not in ("inference", DYNAMICS) and self.placement[s] == host_at]
        host = self.parts[host_at]
        if host.host_view("weights") is None or host.host_view("rotations") is None:
            raise SwishbenchError(f"overlap: inference runs on '{host_at}', which keeps no host buffers; overlap needs "
                                  "inference on a CPU placement (e.g. numba:cpu)")
        if others or len(self.parts) < 2:
            raise SwishbenchError(f"overlap: inference must be the only stage on '{host_at}' (here also "
                                  f"{', '.join(others) or 'every stage'}); place the other stages elsewhere, e.g. "
                                  "rest = 'warp:cuda'")
        self._host_at = host_at
        pose = host.host_view("rotations")
        self._pose_set, self._pose_inferred = np.empty_like(pose), np.empty_like(pose)
        self._pose_fresh, self._primed, self._just_primed = False, False, False

    def _overlap_dynamics(self):
        """The host dynamics after the host inference (never twice for one pose: its state
        would advance twice)."""
        if not self._just_primed:
            self.parts[self._host_at].dynamics()

    def _overlap_infer(self):
        """The host inference of the pose last set; its pose is what the next transfer sends."""
        if self._just_primed:  # the frame that filled the pipeline inferred this pose already
            return
        self.parts[self._host_at].inference()
        if self._pose_fresh:
            self._pose_set, self._pose_inferred = self._pose_inferred, self._pose_set
            self._pose_fresh = False
        self._primed = True

    def set_rotations(self, rotations):
        if not self.overlap:
            for part in self.parts.values():
                part.set_rotations(rotations)
            return
        host = self.parts[self._host_at]  # the device parts get this pose with its weights
        host.set_rotations(rotations)
        np.copyto(self._pose_set, host.host_view("rotations"))
        self._pose_fresh = True

    def _reader(self, name):
        producer = PRODUCER.get(name, "unpack" if name == "textures" else "deform")
        if producer in self.layout.stages:
            return self._part(producer)
        for part in self.parts.values():
            if part.has_buffer(name):
                return part
        raise self.missing_buffer(name)

    def read(self, name):
        return self._reader(name).read(name)

    def read_rows(self, name, start, stop):
        return self._reader(name).read_rows(name, start, stop)

    def write(self, name, value):
        if not self.has_buffer(name):
            raise self.missing_buffer(name)
        for part in self.parts.values():
            if part.has_buffer(name):
                part.write(name, value)

    def write_rows(self, name, start, value):
        if not self.has_buffer(name):
            raise self.missing_buffer(name)
        for part in self.parts.values():
            if part.has_buffer(name):
                part.write_rows(name, start, value)

    def synchronize(self):
        for part in self.parts.values():
            part.synchronize()

    def send_staged(self):
        for part in self.parts.values():
            part.send_staged()

    def compile_seconds(self) -> float:
        return sum(p.compile_seconds() for p in self.parts.values())

    def inference(self):
        self._part("inference").inference()

    def dynamics(self):
        self._part(DYNAMICS).dynamics()

    def deform(self):
        self._part("deform").deform()

    def select(self):
        self._part("select").select()

    def unpack(self):
        self._part("unpack").unpack()

    def _transfer(self, name: str, src: str, dst: str, send: bool):
        """Copy ``name`` from one part to another: from a host part's buffer in place, in its
        own dtype, into the destination's staging (pinned, asynchronous on a GPU); between
        two device parts through a host copy (labelled by :meth:`step_mode`). ``send``: the
        copies are queued now even where the destination's frame graph would do them (a
        step timed on its own holds its copies)."""
        source, target = self.parts[src], self.parts[dst]
        if self.overlap and src == self._host_at:
            def with_pose():  # the pose the weights were inferred from, then the weights
                if not self._primed:
                    raise SwishbenchError("overlap: no inference has run yet; run 'inference' (or 'frame') first")
                if target.has_buffer("rotations"):
                    target.upload("rotations", self._pose_inferred)
                target.upload(name, source.host_view(name))
                if send:
                    target.send_staged()

            return with_pose

        def run():
            view = source.host_view(name)
            if view is not None:
                target.upload(name, view)
                if send:
                    target.send_staged()
            else:
                target.write(name, source.read(name))

        return run

    def _plan(self, send: bool = True):
        """The frame as (step name, part or None for a transfer, callable): each stage
        from its part's own :meth:`stage_sequence` (graph replays on a GPU part); ``send``:
        see :meth:`_transfer` (the whole frame leaves the copies to the parts' frames)."""
        steps, done = [], set()
        own = {where: dict(part.stage_sequence()) for where, part in self.parts.items()}
        for stage in self.layout.stages:
            dst = self.placement[stage]
            for name in STAGE_INPUTS[stage]:
                src = self.placement[PRODUCER[name]]
                if src != dst and (name, dst) not in done:
                    what = "rotations+weights" if self.overlap and src == self._host_at else name
                    steps.append((f"transfer {what} {src} -> {dst}", None, self._transfer(name, src, dst, send)))
                    done.add((name, dst))
            run = own[dst][stage]
            if self.overlap and stage in ("inference", DYNAMICS):
                run = self._overlap_infer if stage == "inference" else self._overlap_dynamics
            steps.append((stage, dst, run))
        return steps

    def stage_sequence(self):
        return [(name, run) for name, _, run in self._plan()]

    def frame(self):
        """Each part's own frame (one graph replay on a GPU part) with the transfers
        between, where every part's stages are contiguous in the frame; else step by step.
        With ``overlap``: the device work first (asynchronous), then the host inference."""
        if not hasattr(self, "_frame_calls"):
            plan = self._plan(send=False)
            if self.overlap:  # the host stages last: they run under the device's frame
                host = ("inference", DYNAMICS)
                plan = [step for step in plan if step[0] not in host] + [p for p in plan if p[0] in host]
            runs = [where for i, (_, where, _) in enumerate(plan)
                    if where is not None and (i == 0 or plan[i - 1][1] != where)]
            whole = len(runs) == len(set(runs))
            calls, last = [], None
            for _, where, run in plan:
                if where is None or not whole or (self.overlap and where == self._host_at):
                    calls.append(run)
                elif where != last:
                    calls.append(self.parts[where].frame)
                last = where
            self._frame_calls = calls
        if self.overlap and not self._primed:  # the first frame fills the pipeline: its outputs are this pose's
            self._overlap_infer()
            if self.layout.runs(DYNAMICS):
                self._overlap_dynamics()
            self._just_primed = True
        try:
            for call in self._frame_calls:
                call()
        finally:
            self._just_primed = False

    # -- labels for the measurement ----------------------------------------------------
    def _where(self, step: str) -> str | None:
        return self.placement.get(step)

    def step_mode(self, step):
        where = self._where(step)
        if where is not None:
            return self.parts[where].step_mode(step)
        if step == "frame":
            return " + ".join(dict.fromkeys(p.step_mode("frame") for p in self.parts.values()))
        return "host"  # a transfer: host cast into staging, then an asynchronous copy

    def launches(self, stage):
        where = self._where(stage)
        return self.parts[where].launches(stage) if where else None

    def compute_precision(self):
        out = {}
        for where, part in self.parts.items():
            out.update(part.compute_precision())
        return {s: out[s] for s in self.layout.stages if s in out}

    def timer(self, step=None):
        """A stage's own part's timer (device events on a GPU part); transfers and the frame
        by the host wall clock after synchronising every part (they span devices)."""
        where = self._where(step) if step else None
        if where is not None:
            return self.parts[where].timer(step)
        return super().timer()


def backend_options(options: Mapping | None, backend: str) -> dict:
    """Options are namespaced by backend name: {"torch": {"compile": True}, "warp": {...}}."""
    return dict((options or {}).get(backend, {}))


def prepare_runtime(model, placement: str | Mapping[str, str], players: int, dtype: str | Mapping[str, str] = "float32",
                    drama: float = 1.0, decay: float = 0.0, options: Mapping | None = None,
                    layout: Layout | None = None) -> float:
    """Compile ahead what :func:`build_runtime` with the same arguments will run
    (:meth:`Backend.prepare`); seconds spent. A mixed placement compiles in its parts'
    constructors, as before."""
    if isinstance(placement, str):
        placement = {s: placement for s in RUNTIME_STAGES}
    lay = layout or Layout.full(players)
    places = {placement[s] for s in lay.stages if s in placement} or {placement["inference"]}
    if len(places) != 1:
        return 0.0
    place = next(iter(places))
    backend, device = parse_placement(place)
    return get_backend(backend).prepare(model, device, dtype if isinstance(dtype, str) else dtype[place], players,
                                        drama=drama, decay=decay, options=backend_options(options, backend),
                                        layout=lay)


def build_runtime(model, placement: str | Mapping[str, str], players: int, dtype: str | Mapping[str, str] = "float32",
                  drama: float = 1.0, decay: float = 0.0, options: Mapping | None = None,
                  layout: Layout | None = None, overlap: bool = False) -> Runtime:
    """A runtime for ``placement``: one ``"backend:device"`` for every stage, or a mapping
    stage -> ``"backend:device"``. ``dtype``: one for all, or per ``"backend:device"``.
    ``options``: per backend name, e.g. ``{"torch": {"cuda_graph": True}}``. ``layout``:
    which players use which stage (default: all use all). ``overlap``: a mixed placement's
    device frame runs under the host inference of the next pose (see :class:`MixedRuntime`)."""
    if isinstance(placement, str):
        placement = {s: placement for s in RUNTIME_STAGES}
    lay = layout or Layout.full(players)
    places = {placement[s] for s in lay.stages if s in placement} or {placement["inference"]}
    dtypes = {p: dtype for p in places} if isinstance(dtype, str) else dict(dtype)
    if len(places) == 1:
        if overlap:
            raise SwishbenchError(f"overlap: '{next(iter(places))}' runs every stage; overlap needs inference on a CPU "
                                  "placement and the rest on another (e.g. inference = 'numba:cpu', rest = 'warp:cuda')")
        backend, device = parse_placement(next(iter(places)))
        return get_backend(backend).runtime(model, device, dtypes[next(iter(places))], players, drama=drama,
                                            decay=decay, options=backend_options(options, backend), layout=lay)
    return MixedRuntime(model, placement, dtypes, players, drama=drama, decay=decay, options=options, layout=lay,
                        overlap=overlap)
