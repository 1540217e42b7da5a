# Three 30 x 420 px walls: from the top at x = 0.28, from the bottom at x = 0.5, from the top at
# x = 0.72 of the width. The way zig-zags under, over and under them through 180 px gaps;
# corridors between walls are 234 px wide, room enough for the 191 x 59 px table to turn
# upright (a 192 px circle) anywhere along them.
TABLE: [[0.12, 0.25, 3.14]]
OBSTACLES:
  POSITIONS: [[0.28, 0.35], [0.5, 0.65], [0.72, 0.35]]
  SIZES: [[30, 420], [30, 420], [30, 420]]  # px
GOAL: [0.88, 0.25]
OBSTACLE_MODE: all
