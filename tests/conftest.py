"""Shared fixtures: seeded scenes and small helpers (keep additive; everyone uses it)."""
from __future__ import annotations

import socket

import numpy as np
import pytest

from link.geodesy import Origin


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def origin() -> Origin:
    """The default site origin (ArduPilot SITL home)."""
    return Origin()


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: the same scene on every run."""
    return np.random.default_rng(20260613)


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()
