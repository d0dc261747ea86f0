# ORCA-F (SPEC 9): preferred velocity = clip(goal-seeking velocity + formation_gain * v_f, max_speed);
# ORCA (formation/baselines/orca.py, RVO2-equivalent core) then picks the allowed velocity nearest to it.
# Tuned on training seeds 1000-1002 (never the evaluation seed 0): docs/baselines.md has the table.
name: orca_f
kind: baseline
controller: orca_f   # the built-in controller; a variant (defaults: [orca_f, _self_], its own name) keeps it
goal_gain: 1.0          # 1/s: full speed beyond 1 m from the slot, linear slow-down inside (as `straight`);
                        # 2.0 scored the same within noise (docs/baselines.md)
formation_gain: 0.5     # weight of the consensus velocity v_f in the preferred velocity. 1.0 (the plain sum)
                        # lost 5-10 points in medium/dense to deadlocks (the formation term holding agents
                        # behind a blocked one); 0.5 kept most of the formation-keeping; 0.25/0.75 within noise
time_horizon: 5.0       # s, against other agents (reciprocal, half responsibility); 2 and 10 within noise
time_horizon_obst: 5.0  # s, against obstacle discs (full responsibility): 3 and 8 both lost ~5 points dense
                        # (shorter reacts too late to 1 m/s obstacles, longer over-constrains and deadlocks)
time_horizon_wall: 0.5  # s: speed toward the bound limited to gap / 0.5 s (never left the field in tuning)
agent_margin: 0.05      # m added to the combined radius against agents: ORCA allows exact contact, where
                        # float32 positions alone register collisions (0.0 gave 11-43 % agent collisions)
obstacle_margin: 0.05   # m, the same against obstacles; 0.1-0.2 made narrow gaps impassable (more timeouts)
wall_margin: 0.0        # m: the centre is kept this far inside the bound
obstacles_hard: false   # obstacle lines soft in ORCA's 3-D fallback (lp3 minimises the largest violation of
                        # all lines); RVO2's hard treatment (right for static polygons) scored 1-5 points
                        # lower here, where a non-reactive dynamic obstacle can make the hard set infeasible
neighbor_dist: null     # m, only entities nearer than this give a line; null: the sensing radius (6 m), which
                        # also caps a number given here
max_neighbors: 10       # RVO2's cap on agent neighbours (N = 3 never reaches it)
