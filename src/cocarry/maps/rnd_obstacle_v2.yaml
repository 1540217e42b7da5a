# Training maps of the paper ("rnd_obstacle_v2" in the reference), same numbers and keys.
# Positions are fractions of the 1200 x 600 px window; theta in radians (3.14: the human's end
# leads towards the goals on the right). An episode uses one initial pose, a non-empty subset of
# the obstacles and one goal. The built-in set "train" keeps the first 3 poses as the paper
# counts them (3 x 7 x 3 = 63); "train4" uses all 4 (84).
TABLE: [[0.2, 0.2, 3.14], [0.2, 0.4, 3.14], [0.2, 0.6, 3.14], [0.2, 0.8, 3.14]]
OBSTACLES:
- POSITIONS: [[0.4, 0.5], [0.6, 0.3], [0.6, 0.7]]
  SIZES: [[50, 50]]  # px, one size for every obstacle
GOAL: [[0.8, 0.3], [0.8, 0.5], [0.8, 0.7]]
