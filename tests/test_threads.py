"""samv3d.threads: the thread count from SAMV3D_THREADS, results in input order, errors where
their result would have come."""

from __future__ import annotations

import time

import pytest

from samv3d.threads import n_threads, ordered_map


def test_n_threads(monkeypatch):
    monkeypatch.setenv("SAMV3D_THREADS", "3")
    assert n_threads() == 3
    monkeypatch.setenv("SAMV3D_THREADS", "0")
    assert n_threads() == 1
    monkeypatch.delenv("SAMV3D_THREADS")
    assert 1 <= n_threads() <= 4
    monkeypatch.setenv("SAMV3D_THREADS", "many")
    with pytest.raises(ValueError, match="SAMV3D_THREADS"):
        n_threads()


@pytest.mark.parametrize("workers", [1, 2, 4])
def test_ordered_map_keeps_the_order(workers):
    def slow(i):
        time.sleep(0.002 * ((7 * i) % 5))
        return i * i

    assert list(ordered_map(slow, iter(range(23)), workers)) == [i * i for i in range(23)]


def test_ordered_map_raises_in_order():
    def f(i):
        if i == 5:
            raise KeyError(i)
        return i

    got = []
    with pytest.raises(KeyError):
        for x in ordered_map(f, range(20), 3):
            got.append(x)
    assert got == [0, 1, 2, 3, 4]
