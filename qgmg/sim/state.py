"""The world's state s_t for a batch of B environments (plain numpy, copyable, picklable)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

_FIELDS = ("pos", "vel", "ee_pos", "ee_hist", "vel_hist")


@dataclass
class State:
    """Every field has a leading batch dimension B (float32)."""

    pos: np.ndarray  # (B, P, 3) particle positions
    vel: np.ndarray  # (B, P, 3) particle velocities
    ee_pos: np.ndarray  # (B, 3) capsule centre
    ee_hist: np.ndarray  # (B, H, 3) last H end-effector velocity commands (action/dt), newest first
    vel_hist: np.ndarray  # (B, P, H, 3) last H per-control-step particle velocities, newest first

    def __post_init__(self) -> None:
        for name in _FIELDS:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float32))
        b, p = self.pos.shape[:2] if self.pos.ndim == 3 else (-1, -1)
        h = self.ee_hist.shape[1] if self.ee_hist.ndim == 3 else -1
        expected = {
            "pos": (b, p, 3),
            "vel": (b, p, 3),
            "ee_pos": (b, 3),
            "ee_hist": (b, h, 3),
            "vel_hist": (b, p, h, 3),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if b < 0 or h < 0 or got != shape:
                raise ValueError(
                    f"State.{name} has shape {got}; expected {shape} "
                    "(pos (B,P,3), vel (B,P,3), ee_pos (B,3), ee_hist (B,H,3), vel_hist (B,P,H,3))"
                )

    def __len__(self) -> int:
        return int(self.pos.shape[0])

    @property
    def n_particles(self) -> int:
        """P."""
        return int(self.pos.shape[1])

    @property
    def history(self) -> int:
        """H, the length of the velocity histories."""
        return int(self.ee_hist.shape[1])

    def select(self, idx: int | slice | Sequence[int] | np.ndarray) -> State:
        """The envs at ``idx`` (an int keeps a batch of 1), as a new State with copied arrays."""
        if isinstance(idx, (int, np.integer)):
            idx = [int(idx)]
        return State(**{n: np.array(getattr(self, n)[idx]) for n in _FIELDS})

    def repeat(self, n: int) -> State:
        """A batch-1 state tiled to a batch of ``n``."""
        if len(self) != 1:
            raise ValueError(f"State.repeat needs a batch of 1, got a batch of {len(self)}")
        if n < 1:
            raise ValueError(f"State.repeat needs n >= 1, got {n}")
        return State(**{f: np.repeat(getattr(self, f), n, axis=0) for f in _FIELDS})

    def copy(self) -> State:
        """A deep copy."""
        return State(**{f: getattr(self, f).copy() for f in _FIELDS})

    @staticmethod
    def concat(states: Sequence[State]) -> State:
        """States stacked along the batch dimension (same P and H)."""
        states = list(states)
        if not states:
            raise ValueError("State.concat needs at least one state")
        shapes = {(s.n_particles, s.history) for s in states}
        if len(shapes) != 1:
            raise ValueError(f"State.concat needs the same (P, H) in every state, got {shapes}")
        return State(**{f: np.concatenate([getattr(s, f) for s in states]) for f in _FIELDS})

    def to_dict(self) -> dict[str, np.ndarray]:
        """The arrays by name (for saving)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}
