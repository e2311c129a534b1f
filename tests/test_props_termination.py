"""Termination: the reasons that fired, with undefined bounds never firing a threshold."""
from __future__ import annotations

import pytest

from props.bound import BoundResult
from props.termination import REASONS, TerminationConfig, check_termination, should_stop


def test_bound_threshold_fires_at_or_below_and_reports_every_reason():
    cfg = TerminationConfig(bound_threshold=2.0, max_iterations=100)
    assert check_termination(5, BoundResult(1.5, 0.1), cfg) == {"bound_threshold": True, "max_iterations": False}
    assert check_termination(5, BoundResult(2.0, 0.1), cfg)["bound_threshold"] is True
    assert check_termination(5, BoundResult(2.01, 0.1), cfg)["bound_threshold"] is False
    assert check_termination(5, 1.0, cfg)["bound_threshold"] is True  # a plain value works too
    assert set(check_termination(5, None, TerminationConfig(collision_threshold=0.1))) == set(REASONS)


def test_undefined_bound_never_fires_a_threshold():
    cfg = TerminationConfig(bound_threshold=2.0, collision_threshold=0.1)
    undefined = BoundResult(None, None, "D2 infinite")
    reasons = check_termination(3, undefined, cfg, undefined)
    assert reasons == {"bound_threshold": False, "collision_threshold": False, "max_iterations": False}
    assert not should_stop(reasons)
    assert check_termination(3, None, cfg)["bound_threshold"] is False
    assert check_termination(3, float("nan"), cfg)["bound_threshold"] is False


def test_max_iterations_and_collision_threshold():
    cfg = TerminationConfig(collision_threshold=0.05, max_iterations=10)
    assert check_termination(9, None, cfg)["max_iterations"] is False
    both = check_termination(10, None, cfg, BoundResult(0.04, 1.0, kind="collision"))
    assert both == {"bound_threshold": False, "collision_threshold": True, "max_iterations": True}
    assert should_stop(both)
    assert not should_stop(check_termination(10**6, 0.0, TerminationConfig()))  # all rules off


def test_termination_config_is_validated_by_name():
    with pytest.raises(ValueError, match="max_iterations must be an integer >= 0"):
        TerminationConfig(max_iterations=-1)
    with pytest.raises(ValueError, match="bound_threshold must be a finite number"):
        TerminationConfig(bound_threshold=float("inf"))
    with pytest.raises(ValueError, match=r"unknown TerminationConfig key\(s\) \['max_iter'\]"):
        TerminationConfig.from_dict({"max_iter": 3})
    assert TerminationConfig.from_dict({"max_iterations": 3}).max_iterations == 3
