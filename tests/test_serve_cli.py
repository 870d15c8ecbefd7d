"""Serving a checkpoint written by the training workspace, in process and through the CLI."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from diffpour.common.checkpoint import CheckpointError, load_checkpoint
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.obs_adapter import frames_to_tensor
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset
from diffpour.policy.loading import config_from_checkpoint, load_policy
from diffpour.real_world.serve_policy import make_server
from diffpour.real_world.serving import wire
from diffpour.real_world.serving.config import ServePolicyConfig, ServerConfig, read_secret
from diffpour.real_world.serving.policy_client import PolicyClient, PolicyServerError
from diffpour.real_world.serving.server import PolicyServer
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    TrainDiffusionUnetHybridWorkspace,
)

REPO = Path(__file__).resolve().parents[1]
SECRET = "cli test secret, 16+ bytes"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A single-view checkpoint of the training workspace (normaliser fitted, no training)."""
    root = tmp_path_factory.mktemp("serve_cli")
    store = write_synthetic_pouring_dataset(
        root / "demo.zarr", n_episodes=2, episode_length=12, image_shape=(48, 64),
        cameras=("camera_0",), seed=2,
    )
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(
            "train_diffusion_unet_hybrid",
            overrides=["task=kuka_pouring", "+experiment=tiny", "obs=single_view",
                       f"task.dataset_path={store}",
                       "task.dataset.val_ratio=0.0", "policy.num_inference_steps=3"],
        )
    workspace = TrainDiffusionUnetHybridWorkspace(cfg, output_dir=root / "run")
    dataset = PouringImageDataset(store, cfg.shape_meta, horizon=cfg.horizon,
                                  n_obs_steps=cfg.n_obs_steps, n_action_steps=cfg.n_action_steps)
    normalizer = dataset.get_normalizer()
    workspace.model.set_normalizer(normalizer)
    workspace.ema_model.set_normalizer(normalizer)
    return workspace.save_checkpoint(), ReplayBuffer.open(store)


def observation(rb, t):
    return {"camera_0": np.asarray(rb["camera_0"][t]),
            "robot_state": np.asarray(rb["robot_state"][t]),
            "timestamp": np.float64(rb["timestamp"][t])}


def expected_action(path, rb, t, seed):
    ckpt = load_checkpoint(path)
    policy = load_policy(ckpt, config_from_checkpoint(ckpt), use_ema=True)
    frames = np.stack([rb["camera_0"][t]] * 3)
    state = np.stack([rb["robot_state"][t]] * 3).astype(np.float32)
    batch = {"camera_0": frames_to_tensor(frames, (48, 64))[None],
             "robot_state": torch.from_numpy(state)[None]}
    out = policy.predict_action(batch, generator=torch.Generator().manual_seed(seed))
    return out["action"][0].numpy()


def test_server_from_checkpoint_serves_the_ema_policy(checkpoint):
    path, rb = checkpoint
    with PolicyServer.from_checkpoint(path, ServerConfig(port=0), device="cpu") as server:
        with PolicyClient(*server.address, timeout=10.0) as client:
            info = client.hello()
            assert sorted(info["shape_meta"]["obs"]) == ["camera_0", "robot_state"]
            assert info["obs_format"]["camera_0"]["shape"] == [48, 64, 3]
            assert info["num_inference_steps"] == 3 and info["control_hz"] == 10.0
            assert str(path) in info["policy"]
            actions, _ = client.act(observation(rb, 4), seed=21)
    np.testing.assert_array_equal(actions, expected_action(path, rb, 4, seed=21))


def test_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(CheckpointError, match=f"checkpoint {tmp_path / 'nope.ckpt'}: no such"):
        PolicyServer.from_checkpoint(tmp_path / "nope.ckpt")


def test_cli_names_a_missing_checkpoint_in_one_line(tmp_path):
    missing = tmp_path / "nope.ckpt"
    proc = subprocess.run(
        [sys.executable, "-m", "diffpour.real_world.serve_policy", f"checkpoint={missing}",
         "device=cpu", f"hydra.run.dir={tmp_path / 'serve'}"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip() == f"serve_policy: checkpoint {missing}: no such file"
    assert "Traceback" not in proc.stdout + proc.stderr


def serve_config(path, *overrides):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return compose("serve_policy", overrides=[f"checkpoint={path}", "device=cpu",
                                                  *overrides])


def test_cli_config_refuses_a_public_host_without_a_secret(checkpoint, monkeypatch):
    path, _ = checkpoint
    monkeypatch.delenv("DIFFPOUR_POLICY_SECRET", raising=False)
    with pytest.raises(ValueError, match="host='0.0.0.0' is not a loopback address"):
        make_server(serve_config(path, "host=0.0.0.0"))
    monkeypatch.setenv("DIFFPOUR_POLICY_SECRET", SECRET)
    # Built, never started: nothing is bound.
    assert make_server(serve_config(path, "host=0.0.0.0")).secret == SECRET.encode()


def test_cli_secret_comes_from_the_environment_or_a_file(tmp_path, monkeypatch):
    secret_file = tmp_path / "secret"
    secret_file.write_text(SECRET + "\n")
    monkeypatch.delenv("DIFFPOUR_POLICY_SECRET", raising=False)
    assert read_secret(serve_config("x")) is None
    assert read_secret(serve_config("x", f"secret_file={secret_file}")) == SECRET
    with pytest.raises(ValueError, match=f"cannot read secret_file={tmp_path / 'none'}"):
        read_secret(serve_config("x", f"secret_file={tmp_path / 'none'}"))
    monkeypatch.setenv("DIFFPOUR_POLICY_SECRET", SECRET)
    assert read_secret(serve_config("x")) == SECRET
    with pytest.raises(ValueError, match="give the secret once"):
        read_secret(serve_config("x", f"secret_file={secret_file}"))


def test_the_config_node_gives_every_server_setting_its_default(monkeypatch):
    monkeypatch.delenv("DIFFPOUR_POLICY_SECRET", raising=False)
    node = OmegaConf.load(REPO / "conf" / "serve_policy.yaml")
    node.checkpoint = "run.ckpt"
    settings = ServePolicyConfig.from_node(node)
    assert settings == ServePolicyConfig(checkpoint="run.ckpt")  # the YAML's are the defaults
    assert set(node) - {"hydra"} == {"checkpoint", "device", "use_ema", "secret_file",
                                     *ServerConfig.setting_names()}


def test_the_config_node_sets_every_server_setting(tmp_path, monkeypatch):
    monkeypatch.delenv("DIFFPOUR_POLICY_SECRET", raising=False)
    secret_file = tmp_path / "secret"
    secret_file.write_text(SECRET)
    settings = ServePolicyConfig.from_node(serve_config(
        "x", "host=0.0.0.0", "port=0", "max_header_bytes=4096", "handshake_timeout_s=2",
        "frame_timeout_s=3", "idle_timeout_s=null", "auth_timeout_s=1.5",
        "max_connections=2", "max_sessions=3", "session_ttl_s=0", f"secret_file={secret_file}",
        "seed=4", "control_hz=20", "obs_range_margin=null", "use_ema=false",
    ))
    assert settings.checkpoint == "x" and settings.device == "cpu" and not settings.use_ema
    assert settings.server == ServerConfig(
        host="0.0.0.0", port=0, max_header_bytes=4096, handshake_timeout_s=2.0,
        frame_timeout_s=3.0, idle_timeout_s=None, auth_timeout_s=1.5, max_connections=2,
        max_sessions=3, session_ttl_s=0.0, secret=SECRET, seed=4, control_hz=20.0,
        obs_range_margin=None,
    )
    assert settings.server.secret == SECRET.encode() and SECRET not in repr(settings)


@pytest.mark.parametrize(("override", "message"), [
    ("+max_header=10", r"unknown key\(s\) \['max_header'\] in the serve_policy config"),
    ("port=http", "port must be an integer, found 'http'"),
    ("port=70000", r"port must be in \[0, 65535\], found 70000"),
    ("max_header_bytes=0", "max_header_bytes must be >= 1, found 0"),
    ("idle_timeout_s=-1", "idle_timeout_s must be > 0 or None, found -1"),
    ("frame_timeout_s=soon", "frame_timeout_s must be a number, found 'soon'"),
    ("insecure=maybe", "insecure must be true or false, found 'maybe'"),
    ("seed=-1", r"seed must be in \[0, 9223372036854775807\], found -1"),
    ("checkpoint=???", "checkpoint: missing; give checkpoint=PATH"),
])
def test_a_wrong_key_or_value_is_named(override, message, monkeypatch):
    monkeypatch.delenv("DIFFPOUR_POLICY_SECRET", raising=False)
    with pytest.raises(ValueError, match=message):
        ServePolicyConfig.from_node(serve_config("x", override))


def test_max_header_bytes_is_the_server_limit(checkpoint):
    path, _ = checkpoint
    with PolicyServer.from_checkpoint(path, ServerConfig(port=0, max_header_bytes=256),
                                      device="cpu") as server:
        for pad, code in ((100, "hello"), (300, "error")):
            with socket.create_connection(server.address, timeout=10.0) as sock:
                wire.send_message(sock, "hello", {"pad": "x" * pad})
                reply = wire.recv_message(sock)
            assert reply.type == code, reply
    assert reply.fields["code"] == "frame_too_large" and reply.fields["fatal"]
    assert "exceeds the limit of 256 bytes" in reply.fields["message"]


@pytest.mark.slow
def test_cli_serves_on_an_ephemeral_port_and_stops_on_sigint(checkpoint, tmp_path):
    path, rb = checkpoint
    env = dict(os.environ, HYDRA_FULL_ERROR="1", DIFFPOUR_POLICY_SECRET=SECRET)
    proc = subprocess.Popen(
        [sys.executable, "-m", "diffpour.real_world.serve_policy", f"checkpoint={path}",
         "port=0", "device=cpu", "seed=4", "num_inference_steps=2",
         f"hydra.run.dir={tmp_path / 'serve'}"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("policy server listening on "):
                break
        assert lines and lines[-1].startswith("policy server listening on 127.0.0.1:"), lines
        assert "shared secret" in lines[-1]
        port = int(lines[-1].split()[4].rsplit(":", 1)[1])
        with pytest.raises(PolicyServerError, match="requires a shared secret"):
            PolicyClient("127.0.0.1", port, timeout=30.0).hello()
        with PolicyClient("127.0.0.1", port, timeout=30.0, secret=SECRET) as client:
            info = client.hello()
            assert info["num_inference_steps"] == 2
            first, reply = client.act(observation(rb, 0))
            client.reset()
            again, _ = client.act(observation(rb, 0))
        assert first.shape == (6, 16) and reply["num_inference_steps"] == 2
        np.testing.assert_array_equal(first, again)  # seed=4: each session/episode reseeds
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
        assert "policy server stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
