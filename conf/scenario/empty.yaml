# SPEC 1 [fixed here]: 0 dynamic + 0 static obstacles.
name: empty
num_dynamic: 0
num_static: 0
