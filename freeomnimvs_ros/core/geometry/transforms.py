"""Rigid transforms between named frames, as a TF tree holds them (numpy only, no ROS).

A transform ``parent -> child`` is stored as TF stores it: the child frame's pose in the parent,
``p_parent = R p_child + t``, with R from a unit quaternion (x, y, z, w).
:meth:`TransformTree.transform` composes the edges between any two connected frames.
"""

from __future__ import annotations

import collections
from typing import Sequence

import numpy as np

__all__ = ["TransformTree", "matrix_to_quaternion", "quaternion_to_matrix"]


def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); normalised first, so it must not be zero."""
    x, y, z, w = (float(v) for v in q)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(q)} is not a rotation (zero or not finite)")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """The unit quaternion (x, y, z, w), w >= 0, of a rotation matrix."""
    r = np.asarray(r, dtype=np.float64)
    # the largest of the four squared components divides best (Shepperd's method)
    squares = 1 + np.array([r[0, 0] - r[1, 1] - r[2, 2], -r[0, 0] + r[1, 1] - r[2, 2],
                            -r[0, 0] - r[1, 1] + r[2, 2], r[0, 0] + r[1, 1] + r[2, 2]])
    k = int(np.argmax(squares))
    s = 2 * np.sqrt(squares[k])
    if k == 0:
        q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 1:
        q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    elif k == 2:
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    else:
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    q = np.asarray(q)
    return -q if q[3] < 0 else q


def _matrix(translation: Sequence[float], quaternion: Sequence[float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(quaternion)
    m[:3, 3] = [float(v) for v in translation]
    if not np.isfinite(m[:3, 3]).all():  # tf2 ignores such a transform too (TF_NAN_INPUT)
        raise ValueError(f"translation {tuple(float(v) for v in translation)} is not finite")
    return m


class TransformTree:
    """Named frames joined by fixed transforms (a ``/tf_static`` tree)."""

    def __init__(self) -> None:
        self._edges: dict[str, dict[str, np.ndarray]] = collections.defaultdict(dict)  # a -> b -> T_a_b, both ways
        self._parent: dict[str, str] = {}

    def add(self, parent: str, child: str, translation: Sequence[float], quaternion: Sequence[float]) -> None:
        """The child frame's pose in the parent (a later one for the same child replaces it, as in TF)."""
        parent, child = parent.lstrip("/"), child.lstrip("/")  # TF2 frames carry no leading slash
        if parent == child:
            raise ValueError(f"transform from {parent!r} to itself")
        t = _matrix(translation, quaternion)  # first: a transform refused leaves the tree as it was
        old = self._parent.get(child)
        if old is not None:  # a frame has one parent
            del self._edges[old][child], self._edges[child][old]
        self._edges[parent][child] = t
        self._edges[child][parent] = np.linalg.inv(t)
        self._parent[child] = parent

    @property
    def frames(self) -> list[str]:
        return sorted(f for f, edges in self._edges.items() if edges)

    def transform(self, target: str, source: str) -> np.ndarray:
        """T_target_source (4x4): points of ``source`` into ``target``. Raises KeyError naming the
        frames when they are not connected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return np.eye(4)
        paths = {target: np.eye(4)}  # frame -> T_target_frame, breadth first from the target
        queue = collections.deque([target])
        while queue:
            frame = queue.popleft()
            for nxt, t in self._edges.get(frame, {}).items():
                if nxt not in paths:
                    paths[nxt] = paths[frame] @ t
                    if nxt == source:
                        return paths[nxt]
                    queue.append(nxt)
        known = ", ".join(self.frames) or "none"
        raise KeyError(f"no transform between {target!r} and {source!r} (frames known: {known})")

    def root_of(self, frame: str) -> str:
        """The frame the tree of ``frame`` hangs from (its parents followed up)."""
        frame, seen = frame.lstrip("/"), set()
        while frame in self._parent and frame not in seen:  # a loop of parents ends where it closes
            seen.add(frame)
            frame = self._parent[frame]
        return frame
