# The world of SPEC sections 1-5. Every value here is the spec's, or marked [fixed here] where the paper
# leaves it open (override on the command line, e.g. env.sensing_radius=8).
num_agents: 3                # N; any N >= 2 works with a matching formation (N = 2: the Laplacian formation
                             # error is 0 for every placement, a warning says so; distance_error_m still counts)
formation:
  shape: regular_polygon     # or `offsets` with an explicit list, one [x, y] per agent
  side: 2.0                  # [fixed here] equilateral triangle, 2 m sides (1 m between body edges)
  # offsets: [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]]
field_half: 10.0             # field [-10, 10]^2
bound: 9.5                   # an agent centre beyond +-9.5 is out of bounds; obstacle centres reflect here
dt: 0.1                      # 10 Hz decisions
max_steps: 600               # 60 s episode limit (the table's 600, not the text's 3000)
agent_radius: 0.5
obstacle_radius: 0.5
max_speed: 1.0
goal_distance: 12.0          # [fixed here] |G - S|
start_box: 7.5               # [fixed here] S and G uniform in [-7.5, 7.5]^2
goal_tolerance: 0.25         # half the agent radius
consensus_gain: 0.5          # k_f [fixed here]
sensing_radius: 6.0          # [fixed here]
max_entities: 16             # K nearest sensed entities [fixed here]
sense_walls: true            # [fixed here] nearest point of each out-of-bounds line within range
speed_levels: [0.0, 0.25, 0.5, 0.75, 1.0]
num_directions: 8            # 5 x 8 = 40 discrete actions
obstacle_speed_min: 0.0
obstacle_speed_max: 1.0
# Aimed dynamic obstacles [fixed here]: crossing point C = S + s*12*u + l*n, crossing time 12*s + U[-j, j].
dyn_progress_range: [0.1, 0.9]
dyn_lateral: 1.0
dyn_time_jitter: 2.0
dyn_clear_start: 2.0
dyn_clear_goal: 1.5
dyn_clear_obstacle: 1.0
# Static obstacles in the corridor, gaps always passable.
static_progress_range: [0.15, 0.85]
static_lateral: 2.0
static_clear_slot: 2.0
static_clear_static: 2.5
spawn_attempts: 24           # rejection sampling: candidates per round ...
spawn_rounds: 512            # ... and rounds (a jammed static layout is redrawn whole) before giving up
spawn_pool: 1024             # auto-reset episodes spawned ahead in one batch (0: one spawn per reset); same episodes
compile: false               # torch.compile the step: same episodes, 1.9-2.7x the steps/s after a 20-60 s compile
terminate_on_collision: true # training may set false to continue after a collision
# Sim-to-real options (issue 7), all off by default: the robustness suite turns them on.
dynamics: ideal              # ideal | mecanum (wheel PID chain of conf/robot/mecanum.yaml)
obs_noise_pos: 0.0           # m, std of Gaussian noise on observed positions
obs_noise_vel: 0.0           # m/s, std of Gaussian noise on observed velocities
action_delay: 0              # decisions between choosing a command and executing it
