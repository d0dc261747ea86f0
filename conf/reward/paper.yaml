# SPEC 6: r = a1 r_avoid + a2 r_nav + a3 r_formation, with the marked corrections.
avoid_weight: 50.0        # a1
nav_weight: 80.0          # a2 (also scales the goal bonus: 80 * 5 = 400)
formation_weight: 30.0    # a3
collision_penalty: 5.0    # r_collision
danger_distance: 0.5      # delta: danger zone width between body boundaries
danger_b: 0.5
danger_c: 0.5
goal_bonus: 5.0           # r_goal, once when all agents reach their slots
out_of_bounds_penalty: 0.0  # beyond the paper (0 = SPEC 6): r_avoid also loses this per agent out of the field,
                            # so leaving is no cheaper than a collision (5.0 = r_collision makes the wall a body)
failure_penalty: 0.0      # beyond the paper (0 = SPEC 6): r_avoid also loses this once, when the episode fails by
                          # a collision or an exit. Ending an episode also ends its danger and formation penalties,
                          # so without it a failure can cost less than enduring a crowd (docs/training.md, Session 10)
wall_danger: 0.0          # beyond the paper (0 = SPEC 6): weight of the danger term between each agent's centre and
                          # the field's edge lines, as if the edge were a body (without it, ground by the edge is free)
time_penalty: 0.0         # beyond the paper (0 = SPEC 6): r_avoid also loses this every step, so arriving early pays
                          # (the progress reward's total does not depend on the time taken); use it with
                          # failure_penalty, or a collision or an exit, ending the episode, also ends the cost
