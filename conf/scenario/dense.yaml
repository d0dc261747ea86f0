# SPEC 1 [fixed here]: 15 dynamic + 4 static obstacles.
name: dense
num_dynamic: 15
num_static: 4
