# APF-F (SPEC 9): v = clip(attraction + sum of repulsions + formation_gain * v_f, max_speed).
# Repulsion is Khatib's classic inverse-distance field, gain * (1/rho - 1/rho0) / rho^2 away from the entity
# for a body gap rho below the influence distance rho0, exactly zero beyond it.
# Known failure modes (the paper's): local minima where attraction and repulsion cancel (an obstacle straight
# between an agent and its slot; the formation term holding agents behind a blocked one) and oscillation in
# narrow gaps or beside an obstacle crossing the agent's path. Nothing here escapes them: that is the method.
# Tuned on training seeds 1000-1002 (never the evaluation seed 0): docs/baselines.md has the grid and table.
name: apf_f
kind: baseline
controller: apf_f   # the built-in controller; a variant (defaults: [apf_f, _self_], its own name) keeps it
goal_gain: 1.0          # 1/s, attraction gain * (slot - p) saturated at max_speed: full speed beyond 1 m;
                        # 2.0 changed nothing beyond noise
formation_gain: 0.25    # weight of the consensus velocity v_f; of {0.25, 0.5, 1.0}, 0.25 scored best
                        # (1.0: -7 points in dense, from deadlocks of the formation term), 0 would drop the "F"
dynamic_gain: 0.05      # m^4/s, repulsion gain for dynamic obstacles; grid 0.05-2.0: larger gains freeze the
                        # formation in front of obstacles (timeouts 35-68 % in dense at >= 0.5)
dynamic_influence: 1.5  # m of body gap; grid 0.5-2.0, flat between 0.75 and 1.5 at this gain
static_gain: 0.05       # m^4/s, the same field for static obstacles (tuned together with the dynamic one)
static_influence: 1.5   # m of body gap
agent_gain: 0.2         # m^4/s between agents; 0.05 and 0.5 within noise
agent_influence: 0.5    # m of body gap: below the formation's 1 m gap, so a formation in shape feels none;
                        # 0.3 let agents touch more often in dense
wall_gain: 1.0          # m^4/s for wall points (rho = centre distance to the bound); 0.2 within noise
wall_influence: 1.0     # m; 0.5 within noise (nobody left the field in tuning)
min_gap: 0.05           # m: rho is clamped here so the field stays finite at contact; 0.01/0.1 within noise
per_scenario:           # the paper's arena (scenario=arena) is 0.3x the size at the same speeds; the values above
  arena:                # keep a formation in shape inside agent_influence there and time out in every episode.
    agent_influence: 0.35     # 0.25 (below the arena formation's 0.3 m body gap) scored 1-2 points lower
    dynamic_influence: 1.05   # 0.7 x; tuned on seeds 1000-1001 (docs/baselines.md), never the evaluation seed
    static_influence: 1.05
    wall_influence: 0.7
    min_gap: 0.015
    agent_gain: 0.11          # 0.55 x
    dynamic_gain: 0.0275
    static_gain: 0.0275
    wall_gain: 0.55
