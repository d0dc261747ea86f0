# SPEC 1 [fixed here]: 10 dynamic + 3 static obstacles.
name: medium
num_dynamic: 10
num_static: 3
