"""Graph helpers shared by the feature-track builders (RGB-D window BA, monocular window and global BA)."""

from __future__ import annotations

import numpy as np


def components(n_nodes: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected-component label of each of ``n_nodes`` nodes joined by the undirected edges ``a[i]–b[i]``.

    Labels run 0, 1, ... in the order of each component's smallest node, so they equal the ranks of the
    components' minimum members (what a union-find that keeps the smaller root gives).  One
    ``scipy.sparse.csgraph`` call instead of a Python loop per match."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a = np.asarray(a, np.int64).ravel()
    b = np.asarray(b, np.int64).ravel()
    if n_nodes == 0:
        return np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n_nodes, n_nodes))
    _, labels = connected_components(graph, directed=False)
    # scipy numbers components in the order it meets them scanning nodes 0..n-1: by smallest member
    return labels.astype(np.int64)
