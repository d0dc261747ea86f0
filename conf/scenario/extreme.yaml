# SPEC 1 [fixed here]: 25 dynamic + 6 static obstacles.
name: extreme
num_dynamic: 25
num_static: 6
