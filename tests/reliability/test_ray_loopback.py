"""The embedded Ray binds loopback only (issue 30, item 11).

Ray 2.61 turns a node address of 127.0.0.1 into the machine's routable one and listens on every
interface unless it is told that it runs no cluster; :func:`pipeline.orchestrate.jobs.connect`
gives it both, and puts the environment back after. ``ray.init`` is stood in for here (starting Ray
takes longer than these tests may); a real embedded Ray was checked by hand on a machine with a
routable interface, every socket then on 127.0.0.1 (``ss -ltnp``).
"""

from __future__ import annotations

import os
import sys

import pytest

from pipeline.orchestrate import jobs as D

ray = pytest.importorskip("ray")


@pytest.fixture
def init_calls(monkeypatch):
    """What ``ray.init`` was called with, and the cluster switch at that moment."""
    seen: list[dict] = []

    def fake_init(**kwargs):
        constants = sys.modules["ray._private.ray_constants"]
        switch = os.environ.get(D.RAY_CLUSTER_VAR), constants.ENABLE_RAY_CLUSTER
        seen.append({**kwargs, "switch": switch})

    monkeypatch.setattr(ray, "init", fake_init)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.delenv(D.RAY_CLUSTER_VAR, raising=False)
    return seen


def test_the_embedded_ray_is_started_on_loopback_only(tmp_path, init_calls):
    mode, started, _, saved = D.connect(D.BatchConfig(log_dir=tmp_path, num_cpus=1))
    assert (mode, started) == ("ray embedded", True)
    (call,) = init_calls
    assert call["_node_ip_address"] == "127.0.0.1" and call["switch"] == ("0", False)
    D.restore_network(saved)
    assert D.RAY_CLUSTER_VAR not in os.environ
    assert sys.modules["ray._private.ray_constants"].ENABLE_RAY_CLUSTER == (
        sys.platform not in ("darwin", "win32")
    )


def test_joining_a_cluster_leaves_its_addresses_alone(tmp_path, init_calls, monkeypatch):
    monkeypatch.setattr(D, "check_reachable", lambda address: None)
    *_, saved = D.connect(D.BatchConfig(log_dir=tmp_path, address="10.0.0.1:6379"))
    (call,) = init_calls
    assert saved is None and "_node_ip_address" not in call and call["switch"][0] is None
