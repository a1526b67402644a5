"""`nmpc-lbf bench headroom`'s search (benchmarks.headroom.largest_passing), a pure function: given
"passes at F", the largest passing F within the tolerance, each factor tried once; and the
scene it runs (the shipped scenario1_static made realtime under tb3_burger). No process, no timing."""

from __future__ import annotations

import tomllib

import pytest

from benchmarks import headroom
from benchmarks.headroom import HeadroomSettings, largest_passing


def recording(predicate):
    """`predicate` with a list of the factors it was asked about, in order."""
    asked: list[float] = []

    def passes(factor: float) -> bool:
        asked.append(factor)
        return predicate(factor)

    return passes, asked


@pytest.mark.parametrize("threshold", [1.0, 1.3, 2.0, 3.7, 5.3, 8.0, 11.9, 15.99])
@pytest.mark.parametrize("tolerance", [0.25, 0.5, 1.0])
def test_a_monotone_predicate_gives_the_threshold_within_the_tolerance(threshold, tolerance):
    passes, asked = recording(lambda f: f <= threshold)
    result = largest_passing(passes, 1.0, 16.0, tolerance)
    assert threshold - tolerance <= result.best <= threshold
    assert len(asked) == len(set(asked)), "a factor was tried twice"
    assert [f for f, _ in result.tried] == asked
    assert all(ok == (f <= threshold) for f, ok in result.tried)


def test_it_doubles_then_bisects():
    result = largest_passing(lambda f: f <= 5.3, 1.0, 16.0, 0.5)
    assert [f for f, _ in result.tried] == [1.0, 2.0, 4.0, 8.0, 6.0, 5.0, 5.5]
    assert result.best == 5.0


def test_everything_passing_gives_the_top_of_the_range():
    passes, asked = recording(lambda f: True)
    result = largest_passing(passes, 1.0, 16.0, 0.25)
    assert result.best == 16.0 and asked == [1.0, 2.0, 4.0, 8.0, 16.0]
    assert largest_passing(lambda f: True, 1.0, 12.0, 0.25).best == 12.0  # the top, not a power of two
    assert largest_passing(lambda f: True, 3.0, 3.0, 0.25).best == 3.0  # a range of one factor


def test_nothing_passing_gives_none_after_one_trial():
    passes, asked = recording(lambda f: False)
    result = largest_passing(passes, 1.0, 16.0, 0.25)
    assert result.best is None and asked == [1.0] and result.tried == ((1.0, False),)


def test_a_non_monotone_predicate_gives_a_pass_with_a_failure_within_the_tolerance_above():
    """Passes on [1, 3] and [6, 7] (a noisy machine): doubling fails at 4, so the search stays
    below it and finds the edge at 3; it never claims a factor that failed."""
    predicate = lambda f: f <= 3.0 or 6.0 <= f <= 7.0
    result = largest_passing(predicate, 1.0, 16.0, 0.25)
    assert predicate(result.best) and 2.75 <= result.best <= 3.0
    failed_above = [f for f, ok in result.tried if not ok and f > result.best]
    assert failed_above and min(failed_above) - result.best <= 0.25


def test_a_pass_above_a_failure_is_not_searched_beyond():
    """Fails only at 2 (one noisy trial): the answer is 1.75, below the failure, not the 16 that passes."""
    result = largest_passing(lambda f: f != 2.0, 1.0, 16.0, 0.25)
    assert result.best == 1.75 and (2.0, False) in result.tried


def test_bad_ranges_are_refused():
    for low, high, tolerance in [(0.0, 4.0, 0.5), (4.0, 2.0, 0.5), (1.0, 4.0, 0.0), (-1.0, 4.0, 0.5)]:
        with pytest.raises(ValueError):
            largest_passing(lambda f: True, low, high, tolerance)


def test_the_scene_is_scenario1_static_in_realtime_under_tb3_burger():
    from world_server.scenario import parse_scenario

    settings = HeadroomSettings(duration_s=7.0)
    scenario = parse_scenario(tomllib.loads(headroom.scene_toml(settings)))
    assert scenario.world.name == "scenario1_static" and scenario.world.mode == "realtime"
    assert scenario.world.duration == 7.0 and scenario.realism.scan_period == 0.2
    assert len(scenario.obstacles) == 6 and len(scenario.robots) == 1


def test_arguments_are_checked(capsys):
    for argv in (["--low", "0"], ["--low", "4", "--high", "2"], ["--duration", "30"], ["--repeats", "0"]):
        with pytest.raises(SystemExit):
            headroom.parse_args(argv)
    assert "--duration must be" in capsys.readouterr().err


def test_the_answer_line_names_the_answer_and_what_bounds_it():
    settings = HeadroomSettings(repeats=2)
    line = headroom.answer_line(
        headroom.SearchResult(0.5, ((0.25, True), (0.5, True), (1.0, False), (0.75, False))), settings
    )
    assert line.startswith("headroom: F = 0.5 (") and "2 run(s), a miss or stale brake at F = 0.75;" in line
    assert "the top of the range 16" in headroom.answer_line(headroom.SearchResult(16.0, ((16.0, True),)), settings)
    assert "headroom: none" in headroom.answer_line(headroom.SearchResult(None, ((1.0, False),)), settings)


def test_set_puts_the_agent_settings_into_the_trial_scene():
    import tomllib

    from benchmarks.headroom import HeadroomSettings, scene_toml

    scene = tomllib.loads(scene_toml(HeadroomSettings(agent=(("solver", "rti"), ("planner_after_command", "true")))))
    assert scene["agent"]["solver"] == "rti" and scene["agent"]["planner_after_command"] is True
    assert scene["world"]["mode"] == "realtime" and scene["world"]["realism"] == "tb3_burger"
