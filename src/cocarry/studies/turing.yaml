# cocarry user-study protocol, format version 1: the paper's blinded Turing test.
#
#   cocarry study plan --protocol turing.yaml --participant p01      # the order, for you
#   cocarry study run  --protocol turing.yaml --participant p01 --out study/
#   cocarry study analyze study/ --out report/
#
# Each participant plays 2 sections (map sets) x 2 blocks x 15 trials = 60 trials. In a block,
# 10 trials are with one planner and 5 with the confederate (the same person for every
# participant), shuffled; the participant never learns which. After each trial they answer
# "Was your partner a human or a robot?" (H / R) and the Likert items below.
# Changing anything here (except comments) after a participant started makes
# `study run` refuse to resume them: their plan.json was made with the old protocol.

version: 1                  # protocol format version
name: turing                # stored with every trial (letters, digits, '_', '.', '-')
description: VRNN vs Dec-RRT vs a hidden human partner, unseen maps then holdout maps
seed: 2023                  # with the participant id, seeds every random choice (--seed overrides)

# One section per map set, played in this order: built-in names (train, train4, unseen,
# wall, maze) or map YAML files (relative to this file).
map_sets: [unseen, train]

# Who holds the robot end (blue triangle) in each condition: a partner by built-in name,
# a 'package.module:factory' import path, or 'human' = the confederate (arrow keys or the
# second joystick; see `study run --confederate-device`). Names are never shown on screen.
# Options follow a '?' as in any partner spec. Both planners have a person's timing here (a
# reaction time before the first push, brief idle spells), so neither is told from a person
# by never letting go; the VRNN also pushes at a person's strength (pace=person, its
# default, named here so the protocol does not change with it). `vrnn?pace=lead` and plain
# `rrt` are the paper's planners as published.
conditions:
  vrnn: vrnn?pace=person
  rrt: rrt?hesitate=true
  human: human

# Trials played together: condition -> number of trials. Without `blocks`, every condition
# is its own block of `trials_per_condition` trials (an integer, or condition -> integer).
blocks:
  - name: vrnn
    trials: {vrnn: 10, human: 5}
  - name: rrt
    trials: {rrt: 10, human: 5}

# Order of each section, per participant:
#   blocked          blocks in a random order, each block's trials together, shuffled
#   counterbalanced  block order from a balanced Latin square, row = the number the
#                    participant id ends in (p07 -> 7), trials within blocks shuffled
#   random           all trials of a section shuffled together
order: counterbalanced

# paired: every block of a section plays the same map configurations (each in its own
# order), so the planners meet the same maps; independent: each block draws its own.
scenarios: paired
# study: the configurations come from the study seed alone (the same maps for everyone);
# participant: from the participant's seed.
scenario_seed: study

countdown_s: 3              # 3, 2, 1 over the starting scene before each episode
outcome_s: 1.5              # the outcome ("SUCCESS", "time is up", ...) stays this long
max_steps: 1000             # step limit of an episode (1000 steps at 30 Hz = 33 s)
fps: 30                     # frames = simulation steps per second (30 = real time)
trail: true                 # draw the table's path so far

# Optional ratings after the Turing question, one screen each, keys 1 .. scale (2-9).
likert:
  - id: fluent
    text: "We moved the table together fluently."
    scale: 7
    anchors: [strongly disagree, strongly agree]
  - id: trust
    text: "I could rely on my partner."
    scale: 7
    anchors: [strongly disagree, strongly agree]
