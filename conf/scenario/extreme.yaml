# Beyond the paper (SPEC 1): 25 dynamic + 6 static obstacles, denser than the paper's dense.
name: extreme
num_dynamic: 25
num_static: 6
