"""Distance methods. Each module offers the same function:

``distances(clouds_a, clouds_b, T_world_a, T_world_b, cutoff, ...) -> out``

clouds_a, clouds_b : m Clouds; T_world_a, T_world_b : (m, 4, 4) float64 poses;
cutoff : (m,) float64 metres (inf = exact however far).
out : (m, 11) float64 rows [distance, lower_bound, point_a_world (3),
point_b_world (3), direction_world (3)]; distance = inf (points NaN, direction
0) when nothing lies within the cutoff, lower_bound then a proven bound > cutoff.
"""
from clearance.server.engine.methods import brute, fast, fcl_bvh, paper  # noqa: F401

#: method name -> module
BY_NAME = {"fast": fast, "paper": paper, "fcl": fcl_bvh, "brute": brute}
