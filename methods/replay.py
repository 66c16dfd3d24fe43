"""A replay buffer preallocated as tensors: one row per decision of one env.

Fields and their widths are declared once (``obs``, ``next_obs``, ``actor_out``, ``reward``,
``terminated`` plus whatever extras a method stores, such as the base action at s and s');
``add`` writes N rows at once, ``sample`` gathers a batch with the run's generator. Image
replay (``pixels``): a field's columns from a given one on are camera pixels (0-255), kept as
uint8, a quarter of float32's memory, and handed back as floats.
"""

from __future__ import annotations

import torch

PIXELS = ":pixels"  # the suffix of a field's uint8 part


class ReplayBuffer:
    def __init__(self, capacity: int, fields: dict[str, int], device: torch.device | str = "cpu",
                 pixels: dict[str, int] | None = None):
        """``pixels``: {field: the first of its columns that are pixels}."""
        if capacity < 1:
            raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
        self.capacity, self.device = capacity, torch.device(device)
        self.fields = dict(fields)
        self.pixels = dict(pixels or {})
        self.data = {}
        for name, width in self.fields.items():
            start = self.pixels.get(name, width)
            self.data[name] = torch.zeros((capacity, start) if width else (capacity,), device=self.device)
            if name in self.pixels:
                self.data[name + PIXELS] = torch.zeros((capacity, width - start), dtype=torch.uint8,
                                                       device=self.device)
        self.pos, self.size = 0, 0

    def __len__(self) -> int:
        return self.size

    def add(self, rows: dict[str, torch.Tensor]) -> None:
        """Append n rows (every declared field, first dim n); overwrites the oldest when full."""
        missing = set(self.fields) - set(rows)
        if missing:
            raise KeyError(f"replay rows lack fields {sorted(missing)}")
        n = len(rows[next(iter(self.fields))])
        idx = (torch.arange(n) + self.pos) % self.capacity
        idx = idx.to(self.device)
        for name in self.fields:
            row = rows[name].to(self.device)
            if name in self.pixels:
                start = self.pixels[name]
                self.data[name + PIXELS][idx] = row[:, start:].to(torch.uint8)
                row = row[:, :start]
            self.data[name][idx] = row.to(torch.float32).reshape(self.data[name][:n].shape)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator).to(self.device)
        batch = {name: self.data[name][idx] for name in self.fields}
        for name in self.pixels:
            batch[name] = torch.cat([batch[name], self.data[name + PIXELS][idx].float()], 1)
        return batch

    def state_dict(self) -> dict:
        return {"pos": self.pos, "size": self.size, "fields": self.fields,
                "data": {name: t[:self.size].cpu() for name, t in self.data.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Restore stored rows. Into a buffer of the same capacity the layout is kept (the same
        samples follow); into another capacity (an extended run) the rows go in order, oldest
        first, keeping the newest that fit."""
        if state["fields"] != self.fields:
            raise ValueError(f"stored buffer has fields {state['fields']}, this run {self.fields}")
        size, pos, data = state["size"], state["pos"], state["data"]
        full = pos != size  # only a full buffer (capacity == size) has pos != size
        if not full and size <= self.capacity or full and size == self.capacity:
            self.pos, self.size = pos, size
            for name, t in data.items():
                self.data[name][:size] = t.to(self.device)
            return
        order = torch.cat([torch.arange(pos, size), torch.arange(0, pos)]) if full else torch.arange(size)
        keep = order[-self.capacity:]
        self.pos, self.size = len(keep) % self.capacity, len(keep)
        for name, t in data.items():
            self.data[name][:len(keep)] = t[keep].to(self.device)


class NStepReturns:
    """Turns each env's 1-step transitions into n-step ones before they are stored.

    The row stored for decision t keeps its fields at s_t (obs, actor_out, the base action there)
    and takes those at s' (``next_keys``: next_obs, terminated, the base action at s') from decision
    t+m-1, with ``reward`` = sum_k gamma^k r_{t+k} and ``discount`` = gamma^m, m = n, or fewer where
    the episode ended (terminated, truncated or cut) first. n = 1 gives the 1-step rows unchanged
    (with ``discount`` = gamma).
    """

    def __init__(self, n: int, gamma: float, num_envs: int):
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.n, self.gamma = n, gamma
        self.discounts = [torch.tensor(gamma ** m) for m in range(n + 1)]  # gamma^m, made once
        self.pending: list[list[dict[str, torch.Tensor]]] = [[] for _ in range(num_envs)]
        self.next_keys: tuple[str, ...] = ()  # the fields at s', as the last push named them (for flush)

    def push(self, rows: dict[str, torch.Tensor], next_keys, done: torch.Tensor) -> dict[str, torch.Tensor] | None:
        """Add one decision of every env (``done``: its episode ended there); returns the rows now
        complete (None if none)."""
        self.next_keys = tuple(next_keys)
        ready = []
        for i, queue in enumerate(self.pending):
            queue.append({key: value[i] for key, value in rows.items()})
            if len(queue) == self.n:
                ready.append(self._emit(queue))
            if done[i]:
                while queue:
                    ready.append(self._emit(queue))
        return self._stack(ready)

    @classmethod
    def of_episode(cls, rows: dict[str, torch.Tensor], next_keys, n: int, gamma: float) -> dict[str, torch.Tensor]:
        """The n-step rows of one whole episode given as (T, ...) 1-step rows (its end: done)."""
        steps, queue, out = len(rows["reward"]), cls(n, gamma, 1), []
        for t in range(steps):
            ready = queue.push({k: v[t:t + 1] for k, v in rows.items()}, next_keys, torch.tensor([t == steps - 1]))
            if ready is not None:
                out.append(ready)
        return {key: torch.cat([part[key] for part in out]) for key in out[0]}

    def flush(self) -> dict[str, torch.Tensor] | None:
        """Every env's episode ends here (a cut): emit all pending rows with their shorter sums."""
        ready = []
        for queue in self.pending:
            while queue:
                ready.append(self._emit(queue))
        return self._stack(ready)

    def _emit(self, queue: list[dict]) -> dict[str, torch.Tensor]:
        """The row of the oldest pending decision (removed from ``queue``)."""
        row = dict(queue[0])
        row["reward"] = sum(self.gamma ** k * q["reward"] for k, q in enumerate(queue))
        row["discount"] = self.discounts[len(queue)]
        for key in self.next_keys:
            row[key] = queue[-1][key]
        queue.pop(0)
        return row

    @staticmethod
    def _stack(rows: list[dict]) -> dict[str, torch.Tensor] | None:
        return {key: torch.stack([r[key] for r in rows]) for key in rows[0]} if rows else None
