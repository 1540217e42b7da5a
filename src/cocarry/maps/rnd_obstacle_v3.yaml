# Unseen maps of the paper ("rnd_obstacle_v3" in the reference): the obstacles stand on the
# routes pairs usually took on the training maps. 3 poses x 7 obstacle subsets x 3 goals = 63.
TABLE: [[0.2, 0.2, 3.14], [0.2, 0.4, 3.14], [0.2, 0.6, 3.14]]
OBSTACLES:
- POSITIONS: [[0.6, 0.5], [0.4, 0.3], [0.4, 0.7]]
  SIZES: [[50, 50]]  # px
GOAL: [[0.8, 0.3], [0.8, 0.5], [0.8, 0.7]]
