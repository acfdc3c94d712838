"""Shard planning of the embedded benchmark: which network each shard simulates (no SUMO run)."""

from __future__ import annotations

import numpy as np
import pytest
from omegaconf import OmegaConf

from drift.config import load_config
from drift.data.synth.networks import NETWORKS
from drift.data.synth.sim_inputs import network_index, region_edges
from drift.data.synth.source import allocate, plan


def _synth(profile: str, **changes) -> dict:
    synth = OmegaConf.to_container(load_config(profile).data.synth, resolve=True)
    synth.update(changes)
    return synth


def _km_shares(split: str, synth: dict) -> np.ndarray:
    km = np.array(
        [
            sum(network_index(n).edge_length[e] for e in region_edges(n, split, synth))
            for n in synth["networks"]
        ]
    )
    return km / km.sum()


def _assert_proportional(split: str, count: int, seed: int, synth: dict) -> None:
    """Every prefix of the shards holds each network's km share within one shard, and the whole
    build within one scene: a network with road gets scenes as soon as its share is one scene."""
    jobs = plan(split, count, seed, 64, synth)
    networks, size = list(synth["networks"]), synth["shard_size"]
    shares = _km_shares(split, synth)
    held, done = np.zeros(len(networks)), 0
    for job in jobs:
        assert job.first_index == done and 1 <= job.count <= size
        held[networks.index(job.network)] += job.count
        done += job.count
        assert np.all(np.abs(held - done * shares) <= size), (job.index, held, done * shares)
    assert done == count
    assert np.all(np.abs(held - count * shares) < 1), dict(zip(networks, held, strict=True))


@pytest.mark.parametrize(
    ("split", "count", "seed", "networks"),
    [
        ("test", 60, 4242, None),  # was one 50-scene shard of bs3d and 10 of DRT
        ("test", 40, 0, ["A10KW", "fkk_in"]),  # was all A10KW
        ("test", 40, 4242, ["A10KW", "fkk_in"]),
        ("train", 40, 4242, ["A10KW", "fkk_in"]),
        ("val", 333, 7, None),
    ],
)
def test_small_builds_spread_over_the_networks(
    split: str, count: int, seed: int, networks: list[str] | None
) -> None:
    changes = {"networks": networks} if networks else {}
    _assert_proportional(split, count, seed, _synth("smoke", **changes))


@pytest.mark.parametrize("profile", ["smoke", "cpu"])
def test_profile_splits_cover_every_network_in_proportion(profile: str) -> None:
    synth = _synth(profile)
    for spec in load_config(profile).data.splits:
        _assert_proportional(spec.split, spec.scenes, spec.seed, synth)
        jobs = plan(spec.split, spec.scenes, spec.seed, 64, synth)
        assert {job.network for job in jobs} == set(NETWORKS), spec.split


def test_plan_is_fixed_by_the_request() -> None:
    synth = _synth("smoke")
    assert plan("test", 100, 3, 64, synth) == plan("test", 100, 3, 64, synth)


def test_allocate_keeps_every_prefix_within_one_shard_of_the_quota() -> None:
    # EEVDF's lag bound (allocate's docstring) on random road lengths, shard sizes and counts
    rng = np.random.default_rng(0)
    for _ in range(150):
        km = list(rng.exponential(size=int(rng.integers(1, 6))) ** 2)
        count, size = int(rng.integers(1, 700)), int(rng.choice([1, 3, 7, 50, 100]))
        shards = allocate(km, count, size, list(rng.permutation(len(km))))
        quota = np.bincount([j for j, _ in shards], [n for _, n in shards], len(km))
        assert quota.sum() == count and all(1 <= n <= size for _, n in shards)
        assert np.all(np.abs(quota - count * np.asarray(km) / sum(km)) < 1)
        held, done = np.zeros(len(km)), 0
        for j, n in shards:
            held[j], done = held[j] + n, done + n
            assert np.all(np.abs(held - done * quota / count) < size), (km, count, size)
