name: orca_f
kind: baseline
goal_gain: 1.0
formation_gain: 1.0
