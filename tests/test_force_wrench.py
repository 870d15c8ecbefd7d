"""Wrench-based mass estimation (thesis Table 5.1) and the pouring ratio rho (eq. 4.1)."""

import numpy as np
import pytest

from diffpour.force.wrench import (
    force_increments,
    initial_liquid_mass,
    mass_estimation_table,
    mass_from_wrench,
    mass_increment_indices,
    mass_table_from_wrench,
    pouring_ratio,
    pouring_signals,
    rho_min,
)

# Table 5.1 of the thesis: step, dFx, dFy, dFz [N], |dF| [N], dm [g], truth [g], error [%]
TABLE_5_1 = np.array([
    [2, 0.640, 0.580, 0.210, 0.889, 90.6, 110.0, 17.6],
    [3, 0.440, 0.390, 0.040, 0.589, 60.1, 110.0, 45.4],
    [4, 0.620, 0.540, 0.050, 0.824, 84.0, 110.0, 23.6],
    [5, 0.650, 0.550, 0.310, 0.906, 92.4, 110.0, 16.0],
    [6, 0.610, 0.540, 0.160, 0.830, 84.6, 110.0, 23.1],
    [7, 0.620, 0.570, 0.220, 0.871, 88.7, 110.0, 19.4],
    [8, 0.650, 0.520, 0.230, 0.864, 88.0, 110.0, 20.0],
    [9, 0.700, 0.650, 0.180, 0.972, 99.1, 110.0, 9.9],
])


def test_table_5_1_is_reproduced_from_its_force_columns():
    table = mass_estimation_table(TABLE_5_1[:, 1:4], 110.0, steps=TABLE_5_1[:, 0],
                                  mass_decimals=1)
    # |dF| from the rounded dF columns; the printed 0.871 of step 7 came from unrounded forces
    np.testing.assert_allclose(table.force_magnitude, TABLE_5_1[:, 4], atol=1.5e-3)
    np.testing.assert_allclose(table.delta_mass_g, TABLE_5_1[:, 5], atol=0.051)
    np.testing.assert_allclose(table.error_pct, TABLE_5_1[:, 7], atol=0.051)
    assert round(table.mean_error_pct, 1) == 21.9
    assert round(table.mean_delta_mass_g, 1) == 85.9
    assert round(table.max_error_pct, 1) == 45.4 and table.max_error_step == 3
    assert table.delta_mass_g.min() == pytest.approx(60.1) and table.delta_mass_g.max() == 99.1
    # unrounded masses give the same mean error
    assert round(mass_estimation_table(TABLE_5_1[:, 1:4], 110.0).mean_error_pct, 1) == 21.9
    text = table.to_markdown()
    assert "| 3 | 0.440 | 0.390 | 0.040 | 0.589 | 60.1 | 110.0 | 45.4 |" in text
    assert "mean relative error 21.9 %" in text


def test_mass_table_from_a_recorded_wrench_follows_the_true_mass():
    # a container losing 30 g/s, held at a tilt: the force direction is not vertical
    t = np.arange(0, 10, 0.1)
    mass = 0.35 - 0.03 * t
    direction = np.array([0.3, 0.2, -0.93]) / np.linalg.norm([0.3, 0.2, -0.93])
    wrench = np.zeros((len(t), 12))
    wrench[:, 0:3] = (mass * 9.81)[:, None] * direction + np.array([0.5, -0.2, 0.1])
    wrench[:, 6:9] = 5.0  # the right arm does not matter
    samples = mass_increment_indices(mass, increment_kg=0.05)
    assert len(samples) == 6 and np.all(np.diff(samples) > 0)
    table = mass_table_from_wrench(wrench, samples, mass, arm="left")
    np.testing.assert_allclose(table.ground_truth_g, 50.0, atol=3.1)
    assert table.mean_error_pct < 1e-6  # a pure weight change is recovered exactly
    tilted = wrench.copy()
    tilted[:, 0] += np.linspace(0, 3.0, len(t))  # a drifting lever-arm force adds error
    assert mass_table_from_wrench(tilted, samples, mass).mean_error_pct > 5.0


def test_pouring_ratio_signals():
    container, liquid = 0.12, 0.24
    t = np.arange(0, 30, 0.1)
    held = np.where(t < 5, 0.0, container + liquid)
    pouring = (t >= 12) & (t < 20)
    held = np.where(pouring, container + liquid * (1 - (t - 12) / 8), held)
    held = np.where(t >= 20, container, held)
    wrench = np.zeros((len(t), 12))
    wrench[:, 2] = -held * 9.81 + 0.3  # sensor offset removed by the tare
    total = mass_from_wrench(wrench, "left", tare_index=0)
    np.testing.assert_allclose(total, held, atol=1e-9)
    liquid0 = initial_liquid_mass(total, grasp_index=int(np.argmax(t >= 5)), container_mass=0.12)
    assert liquid0 == pytest.approx(liquid)
    rho = pouring_ratio(total, container, liquid0)
    r_min = rho_min(container, liquid0)
    assert r_min == pytest.approx(1 / 3)
    signals = pouring_signals(rho, r_min)
    assert not signals.grasp_confirmed[t < 5].any() and signals.grasp_confirmed[t >= 5].all()
    assert rho[(t > 6) & (t < 12)] == pytest.approx(1.0)
    assert np.all(np.diff(rho[pouring]) < 0)
    assert not signals.pour_complete[t < 20].any()
    assert 20.0 <= t[signals.completion_index] <= 20.6
    # a failed grasp: rho stays ~0, never confirmed, never complete
    failed = pouring_signals(pouring_ratio(np.full(len(t), 0.01), container, liquid), r_min)
    assert not failed.grasp_confirmed.any() and failed.completion_index == -1


def test_bad_input_is_refused_with_a_clear_message():
    with pytest.raises(ValueError, match=r"forces must be \(N, 3\)"):
        force_increments(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="ground_truth_g must be non-zero"):
        mass_estimation_table(np.ones((2, 3)), [110.0, 0.0])
    with pytest.raises(ValueError, match=r"ee_wrench must be \(T, 12\)"):
        mass_from_wrench(np.zeros((5, 6)))
    with pytest.raises(ValueError, match="must be > 0"):
        rho_min(0.0, 0.0)
