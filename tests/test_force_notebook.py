"""The torque-segmentation notebook runs headless and draws its figures; the force analysis
scores on a real simulated demonstration (the same small dataset)."""

import json
import sys
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.common.schema import gripper_column
from diffpour.dataset.demo_data import ensure_demo_dataset
from diffpour.force.evaluation import payload_errors, segmentation_errors
from diffpour.force.gravity import residual_torque
from diffpour.force.ground_truth import (
    container_mass,
    grain_mass,
    grasp_index,
    resolve_phase_ids,
    simulated_fill,
    true_held_mass,
)
from diffpour.force.payload import estimate_held_mass
from diffpour.force.segmentation import SegmentationConfig

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "torque_segmentation.ipynb"
KERNEL = "diffpour-force-test"
CONF = OmegaConf.load(REPO / "conf" / "segment.yaml")
IDLE = list(CONF.ground_truth.idle_phases)
POUR = list(CONF.ground_truth.pour_phases)


@pytest.fixture(scope="module")
def demo_dataset(tmp_path_factory):
    """One scripted demonstration from the simulator (the notebook's default source)."""
    path = tmp_path_factory.mktemp("force") / "demo.zarr"
    path, made_by = ensure_demo_dataset(path, n_episodes=1, source="auto", cameras=False)
    return path, made_by


@pytest.fixture
def kernel_of_this_python(tmp_path, monkeypatch):
    """A kernel spec that runs ipykernel with the interpreter running the tests (.venv), so
    no other Jupyter installation on the machine can be picked up."""
    spec_dir = tmp_path / "jupyter" / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "diffpour test kernel",
        "language": "python",
    }))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    return KERNEL


def test_notebook_is_stored_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert len(code) >= 6
    assert all(c.outputs == [] and c.execution_count is None for c in code)


@pytest.mark.slow
def test_notebook_runs_and_draws_its_figures(demo_dataset, tmp_path, monkeypatch,
                                             kernel_of_this_python):
    dataset, made_by = demo_dataset
    monkeypatch.setenv("DIFFPOUR_NOTEBOOK_DATASET", str(dataset))
    monkeypatch.setenv("DIFFPOUR_NOTEBOOK_N_EPISODES", "1")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=150, kernel_name=kernel_of_this_python,
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on any failing cell
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    # Fig 5.1, Fig 5.2, the progress detector, rho, raw vs residual, held mass
    assert len(images) >= 6
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert f"dataset {dataset} (existing)" in text
    assert "mean relative error 21.9 %" in text  # Table 5.1
    assert "pour_start" in text and "grasp at step" in text
    if made_by == "sim":  # ground truth: errors against the true events and masses
        assert "errors joint 7 [s]" in text and text.count("| Step |") == 2
        assert "errors progress [s]" in text


def simulated(demo_dataset):
    path, made_by = demo_dataset
    if made_by != "sim":
        pytest.fail("the simulator's collection is not available")
    return ReplayBuffer.open(path, mode="r")


@pytest.mark.slow
def test_true_held_mass_of_a_simulated_demonstration(demo_dataset):
    rb = simulated(demo_dataset)
    episode = rb.get_episode(0)
    seed = rb.attrs["sim_collection"]["episode_seeds"][0]
    fill, count = simulated_fill(seed)
    start = episode["grains_source"][0] + episode["grains_target"][0] + \
        episode["grains_spilled"][0] + episode["grains_flight"][0]
    assert count == start and 0.1 <= fill <= 0.3
    assert grain_mass(episode, rb.attrs, 0) == pytest.approx(fill / count)
    held = true_held_mass(episode, rb.attrs, 0)
    grasp = grasp_index(episode, "left")
    lifted = np.flatnonzero(held)[0]
    assert 0 < grasp < lifted < len(held)  # closed first, lifted later
    assert np.all(held[:lifted] == 0)
    assert held[lifted] == pytest.approx(container_mass(rb.attrs) + fill)
    assert held[np.flatnonzero(held)[-1]] < held[lifted]  # the pour emptied it


@pytest.mark.slow
def test_filled_container_shows_in_the_residual_torque(demo_dataset):
    """Where the simulated left arm holds the filled source still, the residual of its
    recorded torque gives the container + grain mass."""
    rb = simulated(demo_dataset)
    episode = rb.get_episode(0)
    held = true_held_mass(episode, rb.attrs, 0)
    state, torque = episode["robot_state"], episode["joint_torque"]
    t = episode["timestamp"]
    speed = np.abs(np.gradient(state[:, :7], t, axis=0)).max(axis=1)
    before_pour = np.arange(len(t)) < np.flatnonzero(np.isin(
        episode["phase"], resolve_phase_ids(POUR, rb.attrs.get("phase_names"))))[0]
    still = (held > 0) & before_pour & (speed < 0.01)
    assert still.sum() >= 3, "the expert never held the source still"
    residual = np.abs(residual_torque(state, torque)[:, :7])
    assert residual[still].max() > 1.0  # the load is visible in the torque
    # With the hand open and the arm still, what is left after the model's gravity is noise
    # and the servo's small dynamic terms: the load stands well above it. Measured over 98
    # demonstrations (seeds 1000-1099): at most 0.31 of the loaded residual (median 0.29 Nm,
    # max 0.59 Nm against 1.5-3.0 Nm loaded).
    empty_hand = state[:, gripper_column("left")] < 0.5
    assert residual[empty_hand & (speed < 0.01)].max() < 0.5 * residual[still].max()
    estimate = estimate_held_mass(state, torque, arm="left", mode="free_com").mass
    np.testing.assert_allclose(np.median(estimate[still]), np.median(held[still]), rtol=0.1)


@pytest.mark.slow
def test_segmentation_and_payload_scores_on_a_simulated_demonstration(demo_dataset):
    rb = simulated(demo_dataset)
    cfg = SegmentationConfig.from_mapping(OmegaConf.to_container(CONF.segmentation))
    errors = segmentation_errors(rb, cfg, "joint", IDLE, POUR)
    # Every event is found inside the episode. How close it comes is the benchmark's
    # (benchmarks/bench_force_segmentation.py): over 98 demonstrations the worst event of an
    # episode is off by 3.9 s (median) to 30.8 s (max), too spread for a per-episode bound.
    duration = float(np.ptp(rb.get_episode(0, keys=["timestamp"])["timestamp"]))
    assert errors.shape == (1, 3) and np.all(np.isfinite(errors))
    assert np.all(errors < duration)
    # The progress detector (the default) is meant for labels: every event within a second
    # (on 4 smoke demonstrations, seeds 1000-1001 held and interpolated targets, <= 0.1 s).
    progress = segmentation_errors(rb, cfg, "progress", IDLE, POUR,
                                   progress=OmegaConf.to_container(CONF.progress))
    assert progress.shape == (1, 3) and np.all(progress < 1.0)
    score = payload_errors(rb, 0, IDLE, POUR, mode="point", velocity_compensation=True)
    assert score is not None and score.n_steps > 10 and np.isfinite(score.held_mass_error)
    # Through the Jacobian the joint torques see the load better than the wrench |F| / g:
    # true in 98 of 98 demonstrations (the error itself spreads from 18 % to 1700 %).
    assert score.held_mass_error < score.wrench_held_mass_error
