"""Small hand-placed scenarios the environment tests share (px, heading in rad)."""

from __future__ import annotations

from cocarry.sim.scenario import Scenario

# Open floor: the table at rest in the middle, heading 0 (robot end at +x), no obstacles.
OPEN = Scenario(
    table_init=[600.0, 300.0, 0.0],
    goal=[1000.0, 120.0],
    obstacles=[],
    obstacle_sizes=[],
    name="test/open",
)
# The robot's triangle tip (x + 94.5) is 39.5 px short of the goal X's left corner (480 - 46).
NEAR_GOAL = Scenario(
    table_init=[300.0, 300.0, 0.0],
    goal=[480.0, 300.0],
    obstacles=[],
    obstacle_sizes=[],
    name="test/near-goal",
)
