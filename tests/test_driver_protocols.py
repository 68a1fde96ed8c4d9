"""The shipped leader and follower drivers are what the application is written against."""

from __future__ import annotations

import inspect

from drivers.alicia_d import AliciaD, AliciaDConfig
from drivers.piper import Piper, PiperConfig
from drivers.protocols import FollowerDevice, LeaderDevice


def _methods(protocol) -> list[str]:
    return [name for name, value in vars(protocol).items() if callable(value) and not name.startswith("_")]


def test_alicia_d_is_a_leader_device():
    leader = AliciaD(AliciaDConfig(port="/dev/null"))
    assert isinstance(leader, LeaderDevice)


def test_piper_is_a_follower_device():
    follower = Piper(PiperConfig(interface="virtual", channel="protocol-check"))
    assert isinstance(follower, FollowerDevice)


def test_the_drivers_take_the_arguments_the_protocols_name():
    for protocol, driver in ((LeaderDevice, AliciaD), (FollowerDevice, Piper)):
        for name in _methods(protocol):
            wanted = list(inspect.signature(getattr(protocol, name)).parameters)
            have = list(inspect.signature(getattr(driver, name)).parameters)
            assert have[: len(wanted)] == wanted, (driver.__name__, name, have, wanted)
