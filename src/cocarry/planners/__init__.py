"""Robot-side planning: shared control and force allocation (:mod:`.control`), paths of table
poses (:mod:`.paths`) and the RRT baselines on OMPL (:mod:`.rrt`, imported on demand)."""
