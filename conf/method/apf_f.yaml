name: apf_f
kind: baseline
goal_gain: 1.0
formation_gain: 1.0
static_influence: 1.5
