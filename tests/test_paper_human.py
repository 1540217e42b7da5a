"""The ``paper-human`` simulated people: intent from the paper's model, a person's motor layer."""

import dataclasses

import numpy as np
import pytest

from cocarry.data.episode_loop import run_episode
from cocarry.partners.basic import Follower
from cocarry.partners.protocol import make_partner, observation, registered_partners
from cocarry.planners.paper_human import GOES, PaperHuman, draw_paper_traits, paper_human
from cocarry.sim.scenario import Scenario

SC = Scenario(
    table_init=[240, 300, np.pi], goal=[960, 300], obstacles=[[600, 120]], obstacle_sizes=[[50, 50]]
)


def actions(person, frames=60, extra=None):
    person.reset(SC.to_dict())
    out, last = [], np.zeros(2)
    for t in range(frames):
        state = np.array([240.0 + 0.5 * t, 300.0, np.pi, 15.0, 0.0, 0.0])
        obs = observation(t / 30, t, state, last, extra)
        last = person.act(obs)
        out.append(last)
    return np.array(out)


def test_registered_and_seedable():
    assert registered_partners()["paper-human"].endswith(":paper_human")
    a = make_partner("paper-human?traits_seed=3", "human", np.random.default_rng(0))
    b = make_partner("paper-human?traits_seed=3", "human", np.random.default_rng(1))
    c = make_partner("paper-human?traits_seed=4", "human", np.random.default_rng(0))
    assert a.traits == b.traits != c.traits  # traits from the seed, whatever the episode rng
    stranger = paper_human("human", np.random.default_rng(5))
    assert stranger.traits == draw_paper_traits(np.random.default_rng(5))
    with pytest.raises(ValueError, match="traits_seed"):
        paper_human("human", np.random.default_rng(0), traits_seed=-1)
    with pytest.raises(ValueError, match="sight"):
        paper_human("human", np.random.default_rng(0), sight=1)


def test_same_seed_same_actions_and_the_partner_force_is_never_read():
    first = actions(paper_human("human", np.random.default_rng(7)))
    again = actions(paper_human("human", np.random.default_rng(7)))
    sensed = actions(paper_human("human", np.random.default_rng(7)), extra=np.array([0.9, -0.9]))
    assert np.array_equal(first, again) and np.array_equal(first, sensed)
    assert not PaperHuman.wants_partner_force
    assert np.all(np.hypot(*first.T) <= 1.0 + 1e-12)


def test_reaction_time_and_hesitation_let_go_of_the_stick():
    base = draw_paper_traits(np.random.default_rng(0))
    slow = PaperHuman(
        dataclasses.replace(base, start_latency=1.0), "human", np.random.default_rng(0)
    )
    a = actions(slow, frames=40)
    assert np.all(a[:18] == 0.0) and np.abs(a[-1]).max() > 0.05  # >= 0.6 s before the first push
    dithering = PaperHuman(
        dataclasses.replace(base, start_latency=0.1, hesitation_rate=30.0, hesitation_s=0.3),
        "human",
        np.random.default_rng(0),
    )
    b = actions(dithering, frames=90)
    assert np.hypot(*b[30:].T).min() < 0.1 * np.hypot(*a[-10:].T).mean()


def test_leads_a_following_partner_towards_the_goal():
    ep = run_episode(
        SC,
        Follower(),
        paper_human("human", np.random.default_rng(2), traits_seed=2),
        max_steps=150,
        clock="offline",
    )
    assert ep.poses[-1, 0] - ep.poses[0, 0] > 60  # 5 s: on its way to the goal on the right
    assert abs(ep.poses[-1, 2] - np.pi) < 0.2  # the table held level


BLOCKED_SC = Scenario(
    table_init=[240, 300, np.pi], goal=[960, 300], obstacles=[[600, 300]], obstacle_sizes=[[50, 50]]
)


def test_sight_bends_a_future_that_runs_into_an_obstacle_and_keeps_one_that_goes():
    person = paper_human("human", np.random.default_rng(0), traits_seed=1)
    person.reset(BLOCKED_SC.to_dict())
    straight = np.column_stack(
        [np.linspace(300, 820, 18), np.full(18, 300.0), np.full(18, np.pi)]
    )  # 3 s straight through the obstacle at x = 600
    goal = np.asarray(BLOCKED_SC.goal)
    start = float(np.hypot(*(goal - straight[0, :2])))
    bent = person._steer_clear(straight, BLOCKED_SC)
    _, verdict = person._verdict(bent[None], BLOCKED_SC, goal, start)
    assert verdict[0] == GOES
    assert np.array_equal(bent[:, 0], straight[:, 0])  # bent sideways only
    assert 15.0 <= np.abs(bent[:, 1] - 300.0).max() <= 120.0
    assert person._side == np.sign(bent[-1, 1] - 300.0)  # normal (-course_y, course_x) = +y
    above = straight.copy()
    above[:, 1] = 120.0  # the same course, well above the obstacle: it goes as it is
    assert person._steer_clear(above, BLOCKED_SC) is above


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_pairs_with_sight_pass_an_obstacle_that_blind_pairs_drive_into(seed):
    def pair(sight):
        return run_episode(
            BLOCKED_SC,
            paper_human("robot", np.random.default_rng(seed), sight=sight),
            paper_human("human", np.random.default_rng(seed + 100), sight=sight),
            clock="offline",
        ).outcome

    assert pair(True) == "success"
    assert pair(False) == "obstacle"
