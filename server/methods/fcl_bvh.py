"""(placeholder: being written)"""
from __future__ import annotations


def distances(clouds_a, clouds_b, T_world_a, T_world_b, cutoff, *rest):
    raise NotImplementedError("fcl_bvh")
