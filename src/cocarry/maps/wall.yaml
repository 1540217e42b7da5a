# One 50 x 300 px wall across the middle (as in the Diffusion Co-Policy follow-up); the pair
# must carry the table round either end, each leaving 150 px of clearance to the window edge.
TABLE: [[0.2, 0.5, 3.14]]
OBSTACLES:
  POSITIONS: [[0.5, 0.5]]
  SIZES: [[50, 300]]  # px
GOAL: [0.8, 0.5]
OBSTACLE_MODE: all
