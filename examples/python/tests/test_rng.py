"""loca.Rng against an independent transcription of xoshiro256** and the library's distributions:
the generator an agent draws from is the C++ one, bit for bit."""

import copy
import math
import pickle
import re

import numpy as np
import pytest

import loca

MASK = (1 << 64) - 1


def splitmix(x):
    """splitmix64's output function of x (the state step included), as in the xoshiro paper."""
    z = (x + 0x9E3779B97F4A7C15) & MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def rotl(x, k):
    return ((x << k) | (x >> (64 - k))) & MASK


class Xoshiro:
    def __init__(self, seed):
        self.s = [splitmix((seed + i * 0x9E3779B97F4A7C15) & MASK) for i in range(4)]

    def next(self):
        s = self.s
        result = (rotl((s[1] * 5) & MASK, 7) * 9) & MASK
        t = (s[1] << 17) & MASK
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 45)
        return result

    def uniform(self):
        return (self.next() >> 11) * 2.0 ** -53

    def integer(self, n):  # Lemire's multiply-and-reject
        m = self.next() * n
        if m & MASK < n:
            threshold = (2 ** 64 - n) % n
            while m & MASK < threshold:
                m = self.next() * n
        return m >> 64


def stream_seed(seed, run, purpose):
    h = splitmix(seed) ^ ((run * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) & MASK)
    h = splitmix(h) ^ ((purpose * 0xD1B54A32D192ED03) & MASK)
    return splitmix(h)


@pytest.mark.parametrize("seed", [0, 1, 12345, 2 ** 64 - 1])
def test_raw_outputs_are_xoshiro256starstar(seed):
    rng, ref = loca.Rng(seed), Xoshiro(seed)
    assert [rng.next() for _ in range(200)] == [ref.next() for _ in range(200)]


def test_streams_are_derived_as_in_cpp():
    for purpose, code in [("environment", 1), ("agent", 2), ("evaluation", 3), ("initialisation", 4), ("user", 100)]:
        for seed, run in [(1, 0), (3, 4), (2 ** 63, 17)]:
            rng, ref = loca.Rng.stream(seed, run, purpose), Xoshiro(stream_seed(seed, run, code))
            assert [rng.next() for _ in range(5)] == [ref.next() for _ in range(5)]


def test_uniform_integer_normal_categorical():
    rng, ref = loca.Rng(7), Xoshiro(7)
    for _ in range(100):
        assert rng.uniform() == ref.uniform()
        assert rng.uniform(-2.0, 3.0) == -2.0 + 5.0 * ref.uniform()
    for n in [1, 3, 7, 2 ** 40 + 1, 2 ** 64 - 1]:
        for _ in range(50):
            assert rng.integer(n) == ref.integer(n)
    assert rng.bernoulli(0.3) == (ref.uniform() < 0.3)
    # Marsaglia's polar method: a pair per acceptance, the second kept for the next call.
    for _ in range(20):
        while True:
            u, v = 2.0 * ref.uniform() - 1.0, 2.0 * ref.uniform() - 1.0
            s = u * u + v * v
            if 0.0 < s < 1.0:
                break
        f = math.sqrt(-2.0 * math.log(s) / s)
        assert rng.normal() == u * f
        assert rng.normal(1.0, 2.0) == 1.0 + 2.0 * (v * f)
    w = [0.5, 0.0, 1.5, 2.0]
    for _ in range(50):
        x = ref.uniform() * sum(w)
        expect = next(i for i in range(len(w)) if x < sum(w[: i + 1]))
        assert rng.categorical(w) == expect


def test_size_draws_in_order():
    a, b = loca.Rng(3), loca.Rng(3)
    u = a.uniform(size=(2, 3))
    assert u.shape == (2, 3) and u.dtype == np.float64
    assert u.ravel().tolist() == [b.uniform() for _ in range(6)]
    assert a.integer(5, size=4).tolist() == [b.integer(5) for _ in range(4)]
    assert a.normal(size=3).tolist() == [b.normal() for _ in range(3)]


def test_copy_pickle_equality():
    rng = loca.Rng(11)
    rng.normal()  # leaves a spare value in the state
    for other in (rng.copy(), copy.deepcopy(rng), pickle.loads(pickle.dumps(rng))):
        assert other == rng
        mine = rng.copy()
        assert [other.normal() for _ in range(5)] == [mine.normal() for _ in range(5)]
    a, b = rng.copy(), rng.copy()
    a.next()
    assert a != b


@pytest.mark.parametrize("call, message", [
    (lambda: loca.Rng(-1), "seed must lie in [0, 2**64), got -1"),
    (lambda: loca.Rng(1.5), "seed must be an integer, got 1.5"),
    (lambda: loca.Rng(0).integer(0), "n must be positive, got 0"),
    (lambda: loca.Rng(0).categorical([0.0, 0.0]), "weights must have a positive sum"),
    (lambda: loca.Rng(0).categorical([1.0, float("nan")]), "weights must be finite and non-negative, got nan"),
    (lambda: loca.Rng(0).uniform(size=-1), "size must not be negative"),
    (lambda: loca.Rng.stream(1, 0, "other"), "purpose must be one of environment|agent|evaluation"),
])
def test_bad_input(call, message):
    with pytest.raises(loca.Error, match=re.escape(message)):
        call()
