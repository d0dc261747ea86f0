# The paper's real-robot arena (SPEC 11): 6 m x 6 m, 3 robots and 3 moving obstacles, all of radius
# 0.15 m, obstacle speeds 0-1 m/s. Lengths of the main scenarios are scaled by 0.3 (radius 0.5 -> 0.15)
# where the paper gives nothing: formation side, start-goal distance, clearances, goal tolerance, and the
# reward's danger lengths (delta and c of SPEC 6): unscaled, the 0.3 m body gap of the 0.6 m triangle sat inside
# the 0.5 m danger zone, so keeping the formation cost -95 to -109 per step.
name: arena
num_dynamic: 3
num_static: 0
env:
  field_half: 3.0
  bound: 2.85           # centre limit: the body stays inside the 6 m arena
  agent_radius: 0.15
  obstacle_radius: 0.15
  formation:
    shape: regular_polygon
    side: 0.6
  goal_distance: 3.6    # 12 m x 0.3
  start_box: 1.8
  goal_tolerance: 0.075 # half the radius, as in the main scenarios
  dyn_lateral: 0.3
  dyn_time_jitter: 0.6
  dyn_clear_start: 0.6
  dyn_clear_goal: 0.45
  dyn_clear_obstacle: 0.3
  static_lateral: 0.6
  static_clear_slot: 0.6
  static_clear_static: 0.75
reward:
  danger_distance: 0.15 # delta: 0.5 m x 0.3
  danger_c: 0.15        # the danger penalty's length scale: 0.5 m x 0.3 (the same curve at scaled gaps)
