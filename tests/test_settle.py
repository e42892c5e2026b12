"""Every asset settles (issue 16): flak-jacket poses that the quick protocol used to flag.

With bending compliance 1e-4 m/N the bending pairs were as rigid as the edges at the
solver's time step (alpha / dt^2 = 92 against w_i + w_j ~ 1e5 1/kg), the two constraint
sets fought, and one Gauss-Seidel sweep per substep resolved the conflict with net positive
work: the garment under the flak shell kept cycling by several mm, ~0.07-0.09 m/s at the
end of the settle, and these poses were flagged "not settled". The criterion itself
(0.05 m/s, 2 mm) is not to be loosened to get there.
"""

import numpy as np
import pytest

from swishbench.backends import get_backend
from swishbench.config import ProtocolConfig, parse_config
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.simulate import FLAG_NOT_SETTLED, run_protocol, targets

# (twist, side) per spine joint [deg] of quick-preset poses 19, 63, 148 and 239 (seed 0,
# 8 animations x 16 frames + 128 Sobol samples): default_flak flagged all four with the
# former bending compliance (residuals 0.069-0.087 m/s, still cycling after 128 settle
# frames); now they settle at 0.002-0.01 m/s.
FORMERLY_FLAGGED_DEG = [
    [[5.2087, 6.4945], [9.4026, -4.1306], [-6.3049, -5.5825], [2.1957, 3.7076]],
    [[4.2499, -1.0514], [4.389, -1.5312], [-3.7347, -2.9925], [3.3447, 0.3653]],
    [[4.6114, 7.6337], [8.5351, -7.4168], [-10.8416, -0.5221], [3.8439, -2.3199]],
    [[6.5406, -7.7536], [10.9508, -2.8924], [-9.6778, -6.0837], [6.5661, 5.1466]],
]


@pytest.fixture(scope="module")
def flak():
    # The quick preset's garment, solver and protocol are the defaults; small maps (flags ignore them).
    cfg = parse_config({"bake": {"assets": ["default_flak"]}, "normal_map": {"width": 16, "height": 16}})
    return AssetSetup.build(cfg, "default_flak")


def test_settle_criterion_is_not_loosened():
    p = ProtocolConfig()
    assert p.settle_speed == 0.05
    assert p.penetration_tolerance == 0.002
    assert p.settle_damping == 30.0


def test_bending_compliance_is_not_negligible_at_the_time_step(flak):
    """XPBD honours a compliance only where alpha / dt^2 is comparable to w_i + w_j."""
    m = flak.model
    assert m.settings.bend_compliance != m.settings.stretch_compliance
    bend = m.compliance == m.settings.bend_compliance
    i, j = m.constraints[bend].T
    w = m.inv_mass[i] + m.inv_mass[j]
    ratio = (m.compliance[bend] / m.dt**2)[w > 0] / w[w > 0]
    assert np.median(ratio) > 0.2, f"bending pairs are rigid at this time step (median ratio {np.median(ratio):.3g})"


def test_formerly_cycling_flak_poses_settle(flak):
    angles = np.radians(np.array(FORMERLY_FLAGGED_DEG))
    solver = get_backend("numba").cloth_solver(flak.model)
    x, v = run_protocol(flak, solver, angles)
    result = targets(flak, angles, x, v, "numpy")
    speed = flak.config.protocol.settle_speed
    assert not np.any(result.flags & FLAG_NOT_SETTLED), f"residuals {result.residual} m/s (limit {speed})"
    assert (result.flags == 0).all(), f"flags {result.flags}, penetration {result.penetration} m"
    assert result.residual.max() < 0.5 * speed, f"residuals {result.residual} m/s: settled with no margin"
