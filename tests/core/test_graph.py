"""Connected components of the feature-track builders, against a plain union-find."""

import numpy as np

from gasmap.core.graph import components


def union_find_ranks(n, a, b):
    parent = list(range(n))

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    for u, v in zip(a, b):
        ru, rv = find(int(u)), find(int(v))
        if ru != rv:
            parent[max(ru, rv)] = min(ru, rv)
    return np.unique([find(x) for x in range(n)], return_inverse=True)[1]


def test_components_by_hand():
    labels = components(6, np.array([0, 4, 2]), np.array([3, 2, 5]))
    # {0,3}, {1}, {2,4,5}: numbered by their smallest node
    np.testing.assert_array_equal(labels, [0, 1, 2, 0, 2, 2])
    assert len(components(0, [], [])) == 0
    np.testing.assert_array_equal(components(3, [], []), [0, 1, 2])


def test_components_match_union_find_on_random_graphs():
    rng = np.random.default_rng(0)
    for _ in range(100):
        n = int(rng.integers(1, 60))
        m = int(rng.integers(0, 80))
        a, b = rng.integers(0, n, m), rng.integers(0, n, m)
        np.testing.assert_array_equal(components(n, a, b), union_find_ranks(n, a, b))
