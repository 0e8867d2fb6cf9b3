"""Parallel flights never share a UDP port, even instances whose port ranges interleave."""

from __future__ import annotations

from campaign_fly import InstancePool
from flightlib import BASE_PORTS, free_instance


def ports(n: int) -> set[int]:
    return {b + n for b in BASE_PORTS}


def test_the_pool_never_hands_out_two_instances_sharing_a_port():
    pool = InstancePool()
    taken = [pool.take() for _ in range(25)]
    for i, a in enumerate(taken):
        for b in taken[i + 1 :]:
            assert not ports(a) & ports(b), (a, b)
    pool.give(taken[0])
    assert pool.take() not in taken[1:]


def test_single_instances_stay_clear_of_each_other_and_of_instance_0():
    drawn = {free_instance() for _ in range(50)}
    for a in drawn | {0}:
        for b in drawn - {a}:
            assert not ports(a) & ports(b), (a, b)
