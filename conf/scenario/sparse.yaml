# SPEC 1 [fixed here]: 5 dynamic + 2 static obstacles.
name: sparse
num_dynamic: 5
num_static: 2
