"""EpisodeRecorder: sortable unique names, exact contents, misuse errors."""

from __future__ import annotations

import numpy as np
import pytest

from _data_helpers import scenario, simulate
from cocarry.data import recorder as rec
from cocarry.data.episode import EpisodeError, load_episode
from cocarry.data.recorder import EpisodeRecorder, save_numbered, scenario_slug


def _record(r: EpisodeRecorder, sc, n=6, seed=0, plans=False, outcome="success"):
    actions = np.random.default_rng(seed).uniform(-1, 1, (n, 4))
    states = simulate(sc, actions)
    r.start(
        sc, {"source": "human", "participants": ["h3", "h4"], "seed": seed, "extra": {"pair": 2}}
    )
    for t in range(n):
        plan = np.full((4, 3), float(t)) if plans and t % 2 else None
        r.record(states[t], actions[t], reward=0.5 * t, f_int=-t, plan=plan)
    return r.finish(outcome, states[-1]), states, actions


def test_names_are_sortable_unique_and_continue_after_restart(tmp_path):
    r = EpisodeRecorder(tmp_path)
    paths = [_record(r, scenario(name=f"train/start{i}-obs1-goal2"), seed=i)[0] for i in range(3)]
    assert [p.name for p in paths] == [
        "ep-000000-train-start0-obs1-goal2.npz",
        "ep-000001-train-start1-obs1-goal2.npz",
        "ep-000002-train-start2-obs1-goal2.npz",
    ]
    assert r.written == paths
    # a new recorder (e.g. after a crash) appends after the highest index present
    (tmp_path / "ep-000010-other.npz").write_bytes(b"")
    again = _record(EpisodeRecorder(tmp_path), scenario())[0]
    assert again.name == "ep-000011-train-start0-obs1-goal2.npz"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [p.name for p in paths] + ["ep-000010-other.npz", again.name]
    )


def test_two_recorders_in_one_directory_never_overwrite(tmp_path):
    a, b = EpisodeRecorder(tmp_path), EpisodeRecorder(tmp_path)
    names = [_record(r, scenario(), seed=i)[0].name for i, r in enumerate([a, b, a, b])]
    assert len(set(names)) == 4 and len(list(tmp_path.glob("*.npz"))) == 4


def test_name_clash_moves_to_the_next_index(tmp_path, monkeypatch):
    # simulate a racing writer: the directory scan always suggests index 0
    ep = load_episode(_record(EpisodeRecorder(tmp_path / "src"), scenario())[0])
    for i in range(2):
        (tmp_path / f"ep-{i:06d}-train-start0-obs1-goal2.npz").write_bytes(b"theirs")
    monkeypatch.setattr(rec, "next_index", lambda directory, prefix: 0)
    path = save_numbered(ep, tmp_path)
    assert path.name == "ep-000002-train-start0-obs1-goal2.npz"
    assert (tmp_path / "ep-000000-train-start0-obs1-goal2.npz").read_bytes() == b"theirs"


def test_recorded_contents(tmp_path):
    sc = scenario()
    path, states, actions = _record(EpisodeRecorder(tmp_path, prefix="demo"), sc, n=6, plans=True)
    assert path.name.startswith("demo-000000-")
    ep = load_episode(path)
    np.testing.assert_array_equal(ep.states, states[:-1])
    np.testing.assert_array_equal(ep.final_state, states[-1])
    np.testing.assert_array_equal(ep.actions, actions)
    np.testing.assert_array_equal(ep.rewards, [0, 0.5, 1, 1.5, 2, 2.5])
    np.testing.assert_array_equal(ep.interaction_force, [0, -1, -2, -3, -4, -5])
    assert ep.source == "human" and ep.participants == ("h3", "h4") and ep.seed == 0
    assert ep.extra == {"pair": 2} and ep.outcome == "success" and ep.scenario_name == sc.name
    assert np.isnan(ep.plans[0::2]).all()
    np.testing.assert_array_equal(ep.plans[3], np.full((4, 3), 3.0))


def test_actions_are_clipped_when_recorded(tmp_path):
    r = EpisodeRecorder(tmp_path)
    sc = scenario()
    r.start(sc)
    r.record(np.r_[sc.table_init, 0, 0, 0], [2.0, -3.0, 0.5, 1.0], 0.0, 0.0)
    ep = load_episode(r.finish("timeout", np.r_[sc.table_init, 0, 0, 0]))
    np.testing.assert_array_equal(ep.actions, [[1.0, -1.0, 0.5, 1.0]])
    assert ep.source == "synthetic"  # the default


def test_misuse(tmp_path):
    r = EpisodeRecorder(tmp_path)
    with pytest.raises(RuntimeError):
        r.record(np.zeros(6), np.zeros(4), 0, 0)
    with pytest.raises(ValueError, match="unknown episode meta"):
        r.start(scenario(), {"sauce": "human"})
    r.start(scenario())
    with pytest.raises(RuntimeError, match="already"):
        r.start(scenario())
    with pytest.raises(ValueError, match="no steps"):
        r.finish("success", np.zeros(6))
    with pytest.raises(ValueError, match="6 values"):
        r.record(np.zeros(5), np.zeros(4), 0, 0)
    state = np.r_[scenario().table_init, 0, 0, 0]
    r.record(state, np.zeros(4), 0, 0)
    with pytest.raises(EpisodeError, match="outcome"):
        r.finish("exploded", state)
    assert r.in_progress  # nothing lost: fix the call and finish again
    assert r.finish("timeout", state).exists()
    assert not r.in_progress
    with pytest.raises(ValueError, match="prefix"):
        EpisodeRecorder(tmp_path, prefix="a/b")


def test_slug():
    assert scenario_slug("unseen/start2-obs011-goal0") == "unseen-start2-obs011-goal0"
    assert scenario_slug("") == "episode"


def test_plans_of_different_horizons_are_cut_to_the_shortest(tmp_path):
    """A real-time planner shortens its horizon when it runs late; the episode still saves,
    each plan cut to the shortest horizon recorded (its first poses unchanged)."""
    sc = scenario()
    actions = np.zeros((4, 4))
    states = simulate(sc, actions)
    r = EpisodeRecorder(tmp_path)
    r.start(sc, {"source": "robot"})
    horizons = [90, None, 75, 90]
    for t, h in enumerate(horizons):
        plan = None if h is None else np.arange(h * 3, dtype=np.float64).reshape(h, 3) + t
        r.record(states[t], actions[t], reward=0.0, f_int=0.0, plan=plan)
    ep = load_episode(r.finish("timeout", states[-1]))
    assert ep.plans is not None and ep.plans.shape == (4, 75, 3)
    assert np.isnan(ep.plans[1]).all()
    np.testing.assert_array_equal(ep.plans[3], np.arange(225).reshape(75, 3) + 3)
    assert rec.common_plans([None, None]) is None
