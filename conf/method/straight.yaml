# Goal-seeking plus consensus, no avoidance: the no-avoidance reference (SPEC 12's "straight").
name: straight
kind: baseline
goal_gain: 1.0        # 1/s: full speed beyond 1 m from the slot, linear slow-down inside
formation_gain: 1.0   # weight of the consensus velocity v_f (its own gain k_f is env.consensus_gain)
