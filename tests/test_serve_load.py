"""Many misbehaving clients at once beside well-behaved ones, on 127.0.0.1.

The well-behaved clients must get exactly the actions they get from a quiet server, every
misbehaving connection must get nothing but error replies and be closed by the server, and
none of them may leave a session or a connection behind.
"""

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from serve_helpers import episode, tiny_served_policy

from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.fault_clients import BAD_KINDS, bad_client
from diffpour.real_world.serving.server import PolicyServer

SECRET = "load test secret, 16+ bytes"
BAD_CONNECTIONS = 210  # 30 of each kind
GOOD_CLIENTS = 2


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return tiny_served_policy(tmp_path_factory.mktemp("load"))


@pytest.mark.parametrize("secret", [None, SECRET], ids=["loopback", "secret"])
def test_bad_clients_by_the_hundred_leave_good_ones_served(served, secret):
    policy, shape_meta, rb = served
    config = ServerConfig(port=0, seed=7, secret=secret, max_connections=32, auth_timeout_s=2.0)
    with PolicyServer(policy, shape_meta, config) as server:
        address = server.address
        quiet = [episode(address, rb, 5 * i, secret=secret) for i in range(GOOD_CLIENTS)]

        replies: list = []

        def attack(i: int) -> None:
            rng = np.random.default_rng(i)
            replies.append((BAD_KINDS[i % len(BAD_KINDS)],
                            bad_client(address, BAD_KINDS[i % len(BAD_KINDS)], rng)))

        with ThreadPoolExecutor(8) as bad_pool, ThreadPoolExecutor(GOOD_CLIENTS) as good_pool:
            attacks = [bad_pool.submit(attack, i) for i in range(BAD_CONNECTIONS)]
            loaded = [good_pool.submit(episode, address, rb, 5 * i, secret=secret)
                      for i in range(GOOD_CLIENTS)]
            loaded = [f.result(timeout=120) for f in loaded]
            for f in attacks:
                f.result(timeout=120)

        for before, after in zip(quiet, loaded, strict=True):
            np.testing.assert_array_equal(np.stack(before), np.stack(after))
        assert len(replies) == BAD_CONNECTIONS
        for kind, frames in replies:
            assert all(f.type == "error" for f in frames), (kind, [f.type for f in frames])
        refused = {kind for kind, frames in replies if frames}
        assert {"random_bytes", "http_request", "huge_prefix", "bad_json"} <= refused
        # Everything the bad clients opened is gone; they never got a session.
        deadline = time.monotonic() + 10
        while server.connections.open_connections and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not server.connections.open_connections
        assert len(server.sessions) == 0  # the good clients said bye
        np.testing.assert_array_equal(np.stack(episode(address, rb, 0, secret=secret)),
                                      np.stack(quiet[0]))
