"""Random model inputs and small model configs shared by the model, ablation and baseline tests."""

from __future__ import annotations

import torch

from stipgraph.graphmodel.settings.model import ModelConfig


def random_model_inputs(batch: int = 3, frames: int = 5, n_objects: int = 4, dims=(6, 4, 5), seed: int = 0,
                        absent_above: float = 0.4, present_objects: int = 0,
                        object_classes: int | None = None) -> dict[str, torch.Tensor]:
    """One seeded batch in the model's input layout: object slots are real where a uniform draw
    exceeds `absent_above` (the first `present_objects` always); `object_class` holds random
    ids below `object_classes` (0: all zeros; None: no `object_class` key)."""
    generator = torch.Generator().manual_seed(seed)
    dp, dc, do = dims
    mask = torch.rand(batch, frames, n_objects, generator=generator) > absent_above
    mask[:, :, :present_objects] = True
    data = {
        "pedestrian": torch.randn(batch, frames, dp, generator=generator),
        "context": torch.randn(batch, frames, dc, generator=generator),
        "objects": torch.randn(batch, frames, n_objects, do, generator=generator),
        "spatial": torch.randn(batch, frames, n_objects, 8, generator=generator),
        "object_mask": mask,
        "context_spatial": torch.randn(batch, frames, 8, generator=generator),
    }
    if object_classes == 0:
        data["object_class"] = torch.zeros(batch, frames, n_objects, dtype=torch.long)
    elif object_classes is not None:
        data["object_class"] = torch.randint(0, object_classes, (batch, frames, n_objects), generator=generator)
    return data


def small_model_config(**kwargs) -> ModelConfig:
    """A ModelConfig for the inputs above (dims 6, 4, 5), hidden size 16, horizon 7, no dropout."""
    base = dict(pedestrian_dim=6, context_dim=4, object_dim=5, hidden_size=16, edge_dim=8, horizon_frames=7,
                dropout=0.0)
    base.update(kwargs)
    return ModelConfig(**base)


def build_model(config: ModelConfig) -> torch.nn.Module:
    """The network the registry builds for `config.model`; a model that is not a network is a ValueError."""
    from stipgraph.graphmodel.settings import registry

    spec = registry.get(config.model)
    if not spec.neural or spec.config is not ModelConfig:
        raise ValueError(f"{config.model} is not a crossing network")
    return spec.build(config)
