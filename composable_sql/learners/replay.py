"""Replay buffer of transitions with terminated and truncated kept apart."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


class ReplayBuffer:
    """Fixed-capacity ring buffer of (s, a, r, s', terminated, truncated), float32 numpy.

    ``terminated`` (a true end: no bootstrap) and ``truncated`` (a time limit: bootstrap
    as usual) are stored separately; the soft Bellman target uses only ``terminated``.
    """

    FIELDS = ("obs", "act", "rew", "next_obs", "terminated", "truncated")

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, discrete: bool = False):
        if capacity <= 0:
            raise ValueError("replay capacity must be positive")
        self.capacity = capacity
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.int64 if discrete else np.float32)
        self.rew = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.truncated = np.zeros(capacity, np.float32)
        self.ptr = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, act, rew: float, next_obs, terminated: bool, truncated: bool) -> None:
        i = self.ptr
        self.obs[i] = obs
        self.act[i] = act
        self.rew[i] = rew
        self.next_obs[i] = next_obs
        self.terminated[i] = float(terminated)
        self.truncated[i] = float(truncated)
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add_rows(self, rows: dict[str, np.ndarray]) -> None:
        """Append N stored transitions (obs, act, rew, next_obs, terminated), e.g. a pre-fill. Each is marked
        truncated: the rows are a shuffled sample, not episodes, so an n-step window that starts at one ends there
        (``n_step_window``); the TD target bootstraps on truncated steps as usual (only ``terminated`` stops it)."""
        for i in range(len(rows["obs"])):
            self.add(rows["obs"][i], rows["act"][i], float(rows["rew"][i]), rows["next_obs"][i],
                     bool(rows["terminated"][i]), True)

    def sample(
        self, batch: int, rng: np.random.Generator, device: torch.device, n_step: int = 1, gamma: float = 1.0,
    ) -> dict[str, Tensor]:
        """A uniform minibatch as float tensors on ``device`` (indices from ``rng``).

        ``n_step > 1``: each sampled transition t carries the n-step return instead (see ``n_step_window``):
        ``rew`` = sum_{k<m} gamma^k r_{t+k}, ``next_obs`` / ``terminated`` those of transition t+m-1, and
        ``discount`` = gamma^m, m <= n the steps up to the episode's end or the newest stored transition
        (the same rng draw as 1-step sampling).
        """
        idx = rng.integers(0, self.size, size=batch)
        if n_step == 1:
            return {f: torch.as_tensor(getattr(self, f)[idx], device=device) for f in self.FIELDS}
        rew, last, m = self.n_step_window(idx, n_step, gamma)
        out = {f: getattr(self, f)[idx] for f in ("obs", "act", "truncated")}
        out |= {"rew": rew, "next_obs": self.next_obs[last], "terminated": self.terminated[last],
                "discount": np.power(gamma, m).astype(np.float32)}
        return {f: torch.as_tensor(v, device=device) for f, v in out.items()}

    def n_step_window(self, idx: np.ndarray, n: int, gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For start indices idx [B]: (sum_{k<m} gamma^k r_{idx+k} [B], last index idx+m-1 [B], m [B]).

        The window takes step k while k < n, the transition idx+k is stored (at most the newest, ptr - 1,
        ring order), and no earlier step of the window ended its episode (terminated or truncated): an
        episode's end is always the window's last step, so it never reaches into the next episode.
        """
        k = np.arange(n)
        ring = (idx[:, None] + k) % self.capacity  # [B, n] buffer indices of steps idx+k
        stored = k <= ((self.ptr - 1 - idx) % self.capacity)[:, None]  # idx+k is not past the newest
        done = np.maximum(self.terminated[ring], self.truncated[ring]) > 0
        ended_before = np.cumsum(done, axis=1) - done > 0  # an earlier step of the window ended the episode
        take = stored & ~ended_before  # a prefix of the window (both conditions only turn off)
        m = take.sum(axis=1)  # >= 1: step 0 is always stored and never preceded
        rew = (np.where(take, self.rew[ring], 0.0) * gamma ** k).sum(axis=1).astype(np.float32)
        return rew, (idx + m - 1) % self.capacity, m

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Up to n distinct stored states, for the policy's bounded replay-state sample."""
        n = min(n, self.size)
        return self.obs[rng.choice(self.size, size=n, replace=False)].copy()

    def sample_transitions(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Up to n distinct stored transitions: obs [n, S], act [n, A], next_obs [n, S], terminated [n]."""
        idx = rng.choice(self.size, size=min(n, self.size), replace=False)
        return {f: getattr(self, f)[idx].copy() for f in ("obs", "act", "next_obs", "terminated")}

    def state_dict(self) -> dict:
        """Plain tensors and ints (loadable with ``torch.load(weights_only=True)``)."""
        out: dict = {"ptr": self.ptr, "size": self.size, "capacity": self.capacity}
        for f in self.FIELDS:
            out[f] = torch.from_numpy(getattr(self, f)[: self.size].copy())
        return out

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"checkpoint replay capacity {state['capacity']} != configured {self.capacity}"
            )
        ptr, size = int(state["ptr"]), int(state["size"])
        # a buffer that is not full fills rows 0 .. size-1 in order, so its next row is size
        if not (0 <= size <= self.capacity and 0 <= ptr < self.capacity and (size == self.capacity or ptr == size)):
            raise ValueError(f"replay pointer {ptr} / size {size} impossible for capacity {self.capacity}")
        for f in self.FIELDS:
            rows = state[f].shape[0] if state[f].ndim else -1
            if rows != size:
                raise ValueError(f"replay field {f} has {rows} rows, the buffer says {size}")
        self.ptr, self.size = ptr, size
        for f in self.FIELDS:
            getattr(self, f)[: self.size] = state[f].numpy()
