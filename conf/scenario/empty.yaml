# Not a scenario of the paper: no obstacles (a smoke test of reaching the goal in formation).
name: empty
num_dynamic: 0
num_static: 0
