"""Shared fixtures: the Brighton-Edinburgh flight's truth is computed once per test session."""
import pytest

from hil import montecarlo, scenario


@pytest.fixture(scope="session")
def paper_scenario():
    return scenario.load("brighton-edinburgh")


@pytest.fixture(scope="session")
def paper_flight(paper_scenario):
    """The full ~6052 s flight: trajectory, true 200 Hz increments, altimeter fixes."""
    return montecarlo.Flight(paper_scenario)


@pytest.fixture(scope="session")
def short_flight(paper_scenario):
    """The first 300 s of the same flight."""
    return montecarlo.Flight(paper_scenario, 300.0)
