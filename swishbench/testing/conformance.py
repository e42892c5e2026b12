"""Conformance suite: every runtime stage of a backend against the numpy float64 reference.

Plugin authors run it against their own backend::

    import pytest
    from swishbench.testing import conformance_params, check_stage

    @pytest.mark.parametrize("case", conformance_params("mybackend"))
    def test_mybackend(case):
        check_stage(case)

Each case builds a fresh random model and inputs (seeded by the case), poisons the
runtime's outputs (NaN, index -1), feeds the stage the reference inputs, and compares
what it wrote with the reference, within the tolerance of its dtype (:data:`TOLERANCES`).
The ``dynamics`` stage (the players that opt in to secondary motion) is checked from a random
state of moving, cold and teleported players, its weights and its next state; a backend
without it (not in its ``stages``) has those cases skipped, with that reason. A backend may list known failures in its ``xfail`` mapping, ``{(stage, device, dtype):
reason}``: they become ``xfail`` marks with that reason.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass

import numpy as np

from swishbench.backends.base import DYNAMICS, RUNTIME_STAGES
from swishbench.kernels import numpy_dynamics as ref_dynamics
from swishbench.kernels import numpy_runtime as ref
from swishbench.testing.models import random_dynamics_state, random_model, random_rotations, random_textures

# (players, mesh) pairs: 1, 93 and 1024 players; tiny (28) and ~4000-vertex meshes.
SIZES = ((1, "tiny"), (93, "tiny"), (1024, "tiny"), (1, "4k"), (93, "4k"))
# Partial layouts (mesh players, normal-map players) of 93 tiny players, run as whole
# frames: full players overlapping both ranges, mesh only, normals only.
# A layout with dynamic players (mesh, normals, dynamic, first dynamic row): 30 of the 60
# mesh players from row 20, run as a frame from a random state.
LAYOUTS = ((60, 50), (93, 0), (0, 93), (60, 50, 30, 20))
DRAMA, DECAY = 1.3, 0.25

# Per dtype: weights relative to their largest magnitude; positions [m]; normals (unit
# vectors) and textures (in [-1, 1]) absolute; select: slack on the squared distance of
# the chosen key, relative to the squared key scale (near-ties may pick either key);
# state: the dynamics state relative to its largest magnitude (features [rad] ~0.5, residuals
# ~0.03 m: the residual part is held to the weights' tolerance through the weights).
TOLERANCES = {
    "float64": {"weights": 1e-9, "positions": 1e-9, "normals": 1e-8, "textures": 1e-12, "select": 1e-9,
                "state": 1e-9},
    "float32": {"weights": 2e-4, "positions": 2e-5, "normals": 5e-4, "textures": 1e-6, "select": 1e-4,
                "state": 1e-5},
    "float16": {"weights": 3e-2, "positions": 4e-3, "normals": 4e-2, "textures": 2e-3, "select": 2e-2,
                "state": 1e-3},
    "bfloat16": {"weights": 1e-1, "positions": 3e-2, "normals": 1.5e-1, "textures": 1.6e-2, "select": 1e-1,
                 "state": 1e-2},
}


@dataclass(frozen=True)
class Case:
    backend: str
    stage: str  # one of RUNTIME_STAGES, "dynamics" or "frame"
    device: str
    dtype: str
    players: int
    mesh: str
    # (mesh players, normal-map players[, dynamic players, first dynamic row]); None: all use all
    layout: tuple[int, ...] | None = None
    options: str = ""  # the runtime's options as JSON (e.g. '{"triton": true}'); "" for none

    @property
    def id(self) -> str:
        tail = "" if self.layout is None else f"-mesh{self.layout[0]}-normals{self.layout[1]}"
        if self.layout is not None and len(self.layout) > 2:
            tail += f"-dynamic{self.layout[2]}-from{self.layout[3]}"
        if self.options:
            tail += "-" + "-".join(f"{k}={v}" for k, v in json.loads(self.options).items()).replace(" ", "")
        return f"{self.stage}-{self.backend}-{self.device}-{self.dtype}-P{self.players}-{self.mesh}{tail}"

    @property
    def runtime_options(self) -> dict | None:
        return json.loads(self.options) if self.options else None

    @property
    def seed(self) -> int:
        return zlib.crc32(self.id.encode())


def conformance_cases(backend: str, devices=None, dtypes=None, sizes=SIZES, layouts=LAYOUTS,
                      options: dict | None = None) -> list[Case]:
    """Every stage and the frame at each size, and the frame of each partial layout (93
    players), per device and dtype; ``options``: the runtime's (a JSON-able dict). The
    dynamics cases are listed for every backend (:func:`unsupported` says which it lacks)."""
    from swishbench.backends import get_backend

    b = get_backend(backend)
    opts = json.dumps(options, sort_keys=True) if options else ""
    return [
        Case(backend, stage, device, dtype, p, mesh, options=opts)
        for device in (devices or b.devices())
        for dtype in (dtypes or b.dtypes)
        for stage in (*RUNTIME_STAGES, DYNAMICS, "frame")
        for p, mesh in sizes
        if stage in ("frame", DYNAMICS) or stage in b.stages
    ] + [
        Case(backend, "frame", device, dtype, 93, "tiny", layout, options=opts)
        for device in (devices or b.devices())
        for dtype in (dtypes or b.dtypes)
        for layout in layouts
    ]


def unsupported(case: Case, backend) -> str | None:
    """Why ``backend`` cannot run ``case`` (a dynamics case of a backend without the stage), or None."""
    dynamic = case.stage == DYNAMICS or (case.layout is not None and len(case.layout) > 2)
    if dynamic and DYNAMICS not in backend.stages:
        return f"backend '{backend.name}' has no dynamics stage (its stages: {', '.join(backend.stages)})"
    return None


def conformance_params(backend: str, **kwargs):
    """``pytest.param`` per case, with ids, the backend's xfail marks, and skip marks for the
    cases of a stage it does not have."""
    import pytest

    from swishbench.backends import get_backend

    b = get_backend(backend)
    xfail = getattr(b, "xfail", {})
    params = []
    for case in conformance_cases(backend, **kwargs):
        reason = xfail.get((case.stage, case.device, case.dtype))
        marks = [pytest.mark.xfail(reason=reason, strict=False)] if reason else []
        missing = unsupported(case, b)
        if missing:
            marks = [pytest.mark.skip(reason=missing)]
        params.append(pytest.param(case, id=case.id, marks=marks))
    return params


def _reference(model, rotations, textures):
    weights = ref.inference(rotations, model, DRAMA)
    positions, normals = ref.deform(weights, rotations, model)
    index = ref.select(weights, model.db_keys)
    return {"weights": weights, "positions": positions, "normals": normals, "index": index,
            "textures": ref.unpack(index, model, textures, DECAY)}


def _compare(case: Case, name: str, got: np.ndarray, want: np.ndarray, scale: float = 1.0) -> None:
    tol = TOLERANCES[case.dtype][name] * scale
    assert got.shape == want.shape, f"{name}.shape={got.shape}, but should be {want.shape} [{case.id}]"
    if not np.isfinite(got).all():
        bad = np.argwhere(~np.isfinite(got))[0]
        raise AssertionError(f"{name}[{tuple(bad)}]={got[tuple(bad)]}, but should be finite "
                             f"(unwritten or overflow) [{case.id}]")
    err = np.abs(got.astype(np.float64) - want)
    if err.max() > tol:
        where = tuple(np.unravel_index(err.argmax(), err.shape))
        raise AssertionError(f"{name}[{where}]={got[where]}, but should be {want[where]} "
                             f"(|error| {err.max():.3g} > tolerance {tol:.3g}) [{case.id}]")


def _check_index(case: Case, model, weights_in: np.ndarray, got: np.ndarray, want: np.ndarray) -> None:
    assert got.shape == want.shape, f"index.shape={got.shape}, but should be {want.shape} [{case.id}]"
    if ((got < 0) | (got >= len(model.db_keys))).any():
        p = int(np.argmax((got < 0) | (got >= len(model.db_keys))))
        raise AssertionError(f"index[{p}]={got[p]}, but should be in [0, {len(model.db_keys) - 1}] [{case.id}]")
    d = np.sum((weights_in[:, None, :] - model.db_keys[None]) ** 2, axis=-1)
    slack = TOLERANCES[case.dtype]["select"] * float(np.mean(d))
    chosen = d[np.arange(len(got)), got]
    best = d[np.arange(len(got)), want]
    if (chosen > best + slack).any():
        p = int(np.argmax(chosen - best))
        raise AssertionError(f"index[{p}]={got[p]}, but should be {want[p]} [select(weights[{p}], keys)] "
                             f"(distance {chosen[p]:.6g} vs {best[p]:.6g}) [{case.id}]")


def check_stage(case: Case) -> None:
    """Run one conformance case; raises AssertionError with a message of one shape."""
    from swishbench.backends import get_backend

    rng = np.random.default_rng(case.seed)
    model = random_model(case.mesh, seed=case.seed)
    rotations = random_rotations(case.players, rng)
    textures = random_textures(case.players, model, rng)
    want = _reference(model, rotations, textures)
    backend = get_backend(case.backend)
    missing = unsupported(case, backend)
    if missing:
        raise AssertionError(f"{missing} [{case.id}]")
    if case.stage == DYNAMICS:
        _check_dynamics(case, backend, model, rotations, want, rng)
        return
    if case.layout is not None:
        _check_layout(case, backend, model, rotations, textures, want)
        return
    rt = backend.runtime(model, case.device, case.dtype, case.players, drama=DRAMA, decay=DECAY,
                         options=case.runtime_options)
    rt.poison()
    rt.set_rotations(rotations)
    rt.write("textures", textures)
    wscale = float(np.abs(want["weights"]).max())
    if case.stage == "inference":
        rt.inference()
        _compare(case, "weights", rt.read("weights"), want["weights"], wscale)
    elif case.stage == "deform":
        rt.write("weights", want["weights"])
        rt.deform()
        _compare(case, "positions", rt.read("positions"), want["positions"])
        _compare(case, "normals", rt.read("normals"), want["normals"])
    elif case.stage == "select":
        rt.write("weights", want["weights"])
        rt.select()
        _check_index(case, model, want["weights"], rt.read("index"), want["index"])
    elif case.stage == "unpack":
        rt.write("index", want["index"])
        rt.unpack()
        _compare(case, "textures", rt.read("textures"), want["textures"])
    elif case.stage == "frame":
        rt.frame()
        rt.synchronize()
        _check_frame(case, model, rt, want, textures, wscale)
        # The steps a harness times (per-stage CUDA graphs on a GPU) compute the same frame.
        rt.poison()
        rt.set_rotations(rotations)
        rt.write("textures", textures)
        for _, run in rt.stage_sequence():
            run()
        rt.synchronize()
        _check_frame(case, model, rt, want, textures, wscale)
    else:
        raise ValueError(f"unknown stage '{case.stage}'")


def _check_frame(case: Case, model, rt, want, textures, wscale) -> None:
    _compare(case, "weights", rt.read("weights"), want["weights"], wscale)
    _compare(case, "positions", rt.read("positions"), want["positions"])
    # Reduced precision may pick a near-tied key; textures follow the backend's own pick.
    index = rt.read("index")
    _check_index(case, model, want["weights"], index, want["index"])
    _compare(case, "textures", rt.read("textures"), ref.unpack(index, model, textures, DECAY))
    _check_rows(case, rt)


def _check_rows(case: Case, rt) -> None:
    """``read_rows`` / ``write_rows`` (a check of many players in bounded memory) are the
    whole buffer's rows, bit for bit, on every backend, also one whose subclass overrides them."""
    start, stop = case.players // 3, max(case.players // 3 + 1, case.players - 1)
    for name in ("weights", "positions", "index", "textures"):
        got, whole = rt.read_rows(name, start, stop), rt.read(name)[start:stop]
        assert got.dtype == whole.dtype and np.array_equal(got, whole, equal_nan=got.dtype.kind == "f"), (
            f"read_rows('{name}', {start}, {stop}) differs from read('{name}')[{start}:{stop}] [{case.id}]")
    before = rt.read("textures")
    rows = np.full((stop - start, *before.shape[1:]), 0.25)  # exact in every dtype
    rt.write_rows("textures", start, rows)
    after = rt.read("textures")
    assert np.array_equal(after[start:stop], rows), f"write_rows('textures', {start}) did not write its rows [{case.id}]"
    keep = np.ones(len(after), bool)
    keep[start:stop] = False
    assert np.array_equal(after[keep], before[keep]), f"write_rows('textures', {start}) wrote other rows [{case.id}]"


def _check_dynamics(case: Case, backend, model, rotations, want, rng) -> None:
    """The dynamics stage alone, every player dynamic: from the reference's weights and a
    random state, the weights and the next state match the reference's step."""
    from swishbench.backends.base import Layout

    p = case.players
    rt = backend.runtime(model, case.device, case.dtype, p, drama=DRAMA, decay=DECAY, options=case.runtime_options,
                         layout=Layout(p, p, p, dynamic=p))
    state = random_dynamics_state(rotations, model.dynamics, rng)
    rt.poison()
    rt.set_rotations(rotations)
    rt.write("weights", want["weights"])
    rt.write("state", state)
    state = rt.read("state")  # as stored (a float32 state rounds its features)
    weights_in = rt.read("weights")
    rt.dynamics()
    rt.synchronize()
    w_want, s_want = ref_dynamics.dynamics(rt.read("rotations"), weights_in, state, model.dynamics)
    _compare(case, "weights", rt.read("weights"), w_want, float(np.abs(w_want).max()))
    _compare(case, "state", rt.read("state"), s_want, float(np.abs(s_want).max()))


def _check_layout(case: Case, backend, model, rotations, textures, want) -> None:
    """A frame of a partial layout: only the buffers it needs exist, each stage works on
    its players' rows, and what it writes matches the reference for those players."""
    from swishbench.backends.base import Layout

    mesh, normals, dynamic, start = (*case.layout, 0, 0)[:4]
    layout = Layout(case.players, mesh, normals, dynamic=dynamic, dynamic_start=start)
    rt = backend.runtime(model, case.device, case.dtype, case.players, drama=DRAMA, decay=DECAY, layout=layout,
                         options=case.runtime_options)
    have = {name for name in ("rotations", *rt.OUTPUTS, "offsets", "state") if rt.has_buffer(name)}
    assert have == set(layout.buffers()), f"buffers {sorted(have)}, but should be {sorted(layout.buffers())} [{case.id}]"
    rt.poison()
    rt.set_rotations(rotations)
    if dynamic:  # the reference frame with the dynamic players' step, from the state as stored
        rows = layout.span(DYNAMICS)
        rt.write("state", random_dynamics_state(rotations[rows], model.dynamics, rng=np.random.default_rng(case.seed)))
        stored = rt.read("state")
        want = dict(want, weights=want["weights"].copy())
        want["weights"][rows], state_want = ref_dynamics.dynamics(rotations[rows], want["weights"][rows], stored,
                                                                  model.dynamics)
        want["positions"], want["normals"] = ref.deform(want["weights"], rotations, model)
        want["index"] = ref.select(want["weights"], model.db_keys)
    if normals:
        rt.write("textures", textures[case.players - normals:])
    rt.frame()
    rt.synchronize()
    wscale = float(np.abs(want["weights"]).max())
    _compare(case, "weights", rt.read("weights"), want["weights"], wscale)
    if mesh:
        _compare(case, "positions", rt.read("positions")[:mesh], want["positions"][:mesh])
        _compare(case, "normals", rt.read("normals")[:mesh], want["normals"][:mesh])
        assert rt.read("positions").shape[0] == mesh, f"positions hold {rt.read('positions').shape[0]} players, but should hold {mesh} [{case.id}]"
    if normals:
        tail = slice(case.players - normals, case.players)
        index = rt.read("index")
        _check_index(case, model, want["weights"][tail], index, want["index"][tail])
        _compare(case, "textures", rt.read("textures"), ref.unpack(index, model, textures[tail], DECAY))
    if dynamic:
        _compare(case, "state", rt.read("state"), state_want, float(np.abs(state_want).max()))
