"""One rank of a 2-process gloo group started by `torch.multiprocessing.spawn` with torchrun's environment
variables -> a JSON file of what `distributed.session`, `Context.from_main` and `Shard.combine` gave it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from stipgraph.errors import InputError
from stipgraph.graphmodel.training import distributed


class Values:
    """A sample set of scalar windows: `order` and `batch` as the real sample sets have them."""

    def __init__(self, values: list[float]):
        self.values = values

    def order(self, shuffle: bool = False, rng: np.random.Generator | None = None) -> np.ndarray:
        order = np.arange(len(self.values))
        if shuffle:
            rng.shuffle(order)
        return order

    def batch(self, indices) -> dict[str, torch.Tensor]:
        return {"value": torch.tensor([self.values[int(i)] for i in indices], dtype=torch.float64),
                "index": torch.as_tensor(np.asarray(indices, dtype=np.int64))}


def run_rank(rank: int, world_size: int, port: int, folder: str) -> None:
    """The body of one spawned rank; writes FOLDER/rank<r>.json."""
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world_size), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    found: dict = {}
    with distributed.session("cpu") as context:
        found["context"] = [context.rank, context.world_size, context.backend, context.active]
        found["from_main"] = context.from_main(lambda: f"computed by rank {context.rank}")
        try:
            context.from_main(lambda: (_ for _ in ()).throw(InputError("no such file")))
        except InputError as error:
            found["error"] = [type(error).__name__, str(error)]
        samples = Values([1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])  # batches of 3: [3 windows], [3], [1]
        shard = context.shard()
        losses = []
        for batch in shard.batches(samples, 3, np.random.default_rng(0)):
            weighted, value = shard.combine(batch["value"].mean())
            losses.append([value, float(weighted), shard.weight, batch["index"].tolist()])
        found["losses"] = losses
    Path(folder, f"rank{rank}.json").write_text(json.dumps(found))
