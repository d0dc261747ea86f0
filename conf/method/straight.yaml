# Goal-seeking plus consensus, no avoidance: a no-avoidance reference. Not SPEC 12's "straight" stand-in, which
# drives each agent at 1 m/s to its slot with no consensus term; this one adds the consensus velocity and slows
# down within 1 m of the slot.
name: straight
kind: baseline
controller: straight   # the built-in controller; a variant (defaults: [straight, _self_], its own name) keeps it
goal_gain: 1.0        # 1/s: full speed beyond 1 m from the slot, linear slow-down inside
formation_gain: 1.0   # weight of the consensus velocity v_f (its own gain k_f is env.consensus_gain)
