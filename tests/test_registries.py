"""The two registries name the same devices: every driver of robcal.drivers.registry has its
mock in robcal.mocks.serve (the dry-run plays it) or a reason stated here, and every mock plays a
registered driver. Every registered driver is built the one way the registry builds it, its
class's ``from_options`` (declared on the Tracker / Robot base classes)."""

from __future__ import annotations

import inspect

import pytest

from robcal.drivers import registry
from robcal.drivers.robot import Robot
from robcal.drivers.tracker import Tracker
from robcal.mocks import serve

#: a registered driver without a mock, and why (none today: every driver has its mock)
NO_MOCK: dict[str, str] = {}


@pytest.mark.parametrize(("drivers", "mocks"), [(registry.TRACKERS, serve.MOCK_TRACKERS),
                                                (registry.ROBOTS, serve.MOCK_ROBOTS)],
                         ids=["trackers", "robots"])
def test_every_driver_has_its_mock_and_every_mock_its_driver(drivers: dict[str, str],
                                                             mocks: dict[str, str]) -> None:
    assert set(drivers) - set(mocks) == set(NO_MOCK) & set(drivers)
    assert set(mocks) - set(drivers) == set()  # a mock plays a registered driver
    assert all(reason.strip() for reason in NO_MOCK.values())


def test_a_planned_driver_has_no_mock_yet() -> None:
    assert not set(registry.PLANNED_ROBOTS) & set(serve.MOCK_ROBOTS)


@pytest.mark.parametrize(("kind", "name"), [*(("tracker", n) for n in registry.TRACKERS),
                                            *(("robot", n) for n in registry.ROBOTS)])
def test_every_mock_factory_and_driver_class_resolves(kind: str, name: str) -> None:
    factory = serve.mock_factory(kind, name)
    assert list(inspect.signature(factory).parameters) == ["cell", "table", "request"]
    cls = registry.resolve(kind, name)  # type: ignore[arg-type]
    base: type = Tracker if kind == "tracker" else Robot
    assert issubclass(cls, base)
    own = inspect.getattr_static(cls, "from_options")
    assert own is not inspect.getattr_static(base, "from_options"), f"{cls.__name__} builds no way"
    declared = inspect.signature(base.from_options)
    assert list(inspect.signature(cls.from_options).parameters) == list(declared.parameters)


def test_the_base_classes_declare_how_a_driver_is_built() -> None:
    with pytest.raises(NotImplementedError, match="Tracker is not built from an option table"):
        Tracker.from_options({})
    with pytest.raises(NotImplementedError, match="Robot is not built from an option table"):
        Robot.from_options({})
    assert list(inspect.signature(Robot.from_options).parameters) == ["options", "envelope", "where"]
    assert list(inspect.signature(Tracker.from_options).parameters) == ["options", "where"]
