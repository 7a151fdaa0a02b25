"""RealNVP flow densities over pose representations (zuko's ``RealNVP``), and their training.

``FlowDensity`` = a `Skeleton` (pose -> q), a per-dimension standardisation of q fitted on the
training set, and a RealNVP flow (K affine coupling layers over a standard Gaussian base, random
masks, MLP conditioners) trained by maximum likelihood with AdamW and a cosine schedule.
``log_prob`` includes the standardisation's Jacobian, so it is the density of q itself.

Why zuko: maintained, tested bijections with an exact inverse (sampling) and a soft-clamped log
scale (|log s| < ~7 per dimension and layer), which keeps log-likelihoods and their gradients
finite for any input; a compact own RealNVP would be the same maths without those tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import zuko

from holocap.prior.representation import Skeleton


@dataclass
class FlowConfig:
    transforms: int = 6
    hidden: tuple[int, ...] = (128, 128)
    noise: float = 0.01  # Gaussian noise added to q while training (smooths the thin manifold of valid q)

    def state(self) -> dict:
        return {"transforms": self.transforms, "hidden": list(self.hidden), "noise": self.noise}

    @classmethod
    def from_state(cls, state: dict) -> "FlowConfig":
        return cls(int(state["transforms"]), tuple(int(h) for h in state["hidden"]), float(state["noise"]))


def build_flow(features: int, config: FlowConfig, seed: int = 0) -> zuko.flows.Flow:
    torch.manual_seed(seed)  # the random coupling masks
    return zuko.flows.RealNVP(features, transforms=config.transforms, randmask=True,
                              hidden_features=tuple(config.hidden))


class FlowDensity(torch.nn.Module):
    """log p(q) of one pose representation (body or hand)."""

    def __init__(self, skeleton: Skeleton, config: FlowConfig, mean: torch.Tensor | None = None,
                 std: torch.Tensor | None = None) -> None:
        super().__init__()
        self.skeleton = skeleton
        self.config = config
        dim = skeleton.feature_dim
        self.flow = build_flow(dim, config)
        self.register_buffer("mean", torch.zeros(dim) if mean is None else mean.float())
        self.register_buffer("std", torch.ones(dim) if std is None else std.float())

    def log_prob_q(self, q: torch.Tensor) -> torch.Tensor:
        """(N,) log-density of representations q (N, D)."""
        z = (q.to(self.mean.dtype) - self.mean) / self.std
        return self.flow().log_prob(z) - self.std.log().sum()

    def sample_q(self, count: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if generator is not None:  # zuko samples with the global generator
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
        z = self.flow().sample((count,))
        return z * self.std + self.mean

    # ------------------------------------------------------------ persistence
    def state(self) -> dict:
        return {"skeleton": self.skeleton.state(), "config": self.config.state(),
                "flow": {k: v.clone() for k, v in self.flow.state_dict().items()},
                "mean": self.mean.clone(), "std": self.std.clone()}

    @classmethod
    def from_state(cls, state: dict) -> "FlowDensity":
        density = cls(Skeleton.from_state(state["skeleton"]), FlowConfig.from_state(state["config"]),
                      state["mean"], state["std"])
        density.flow.load_state_dict({k: v.float() if v.is_floating_point() else v
                                      for k, v in state["flow"].items()})
        return density


def fit_standardisation(q: torch.Tensor, noise: float) -> tuple[torch.Tensor, torch.Tensor]:
    mean = q.mean(dim=0)
    std = torch.sqrt(q.var(dim=0) + noise**2).clamp_min(1e-3)
    return mean, std


def train_flow(density: FlowDensity, q_train: torch.Tensor, epochs: int, batch_size: int = 256,
               lr: float = 1e-3, weight_decay: float = 1e-4, seed: int = 0, q_val: torch.Tensor | None = None,
               progress=None) -> dict:
    """Maximum-likelihood training (AdamW, cosine annealing); returns the loss history.

    ``progress(step, total, loss)`` is called after every step (the CLI's progress bar).
    """
    generator = torch.Generator().manual_seed(seed)
    mean, std = fit_standardisation(q_train, density.config.noise)
    density.mean.copy_(mean)
    density.std.copy_(std)
    z_train = (q_train - mean) / std
    noise = density.config.noise / std
    steps_per_epoch = max(1, math.ceil(len(z_train) / batch_size))
    total = epochs * steps_per_epoch
    optimiser = torch.optim.AdamW(density.flow.parameters(), lr=lr, weight_decay=weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=total)
    history = {"train_nll": [], "val_nll": []}
    step = 0
    for _ in range(epochs):
        order = torch.randperm(len(z_train), generator=generator)
        running = 0.0
        for start in range(0, len(z_train), batch_size):
            batch = z_train[order[start:start + batch_size]]
            batch = batch + torch.randn(batch.shape, generator=generator) * noise
            loss = -density.flow().log_prob(batch).mean()
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(density.flow.parameters(), 10.0)
            optimiser.step()
            schedule.step()
            step += 1
            running += float(loss.detach())
            if progress is not None:
                progress(step, total, float(loss.detach()))
        history["train_nll"].append(running / steps_per_epoch + float(std.log().sum()))
        if q_val is not None:
            with torch.no_grad():
                history["val_nll"].append(float(-density.log_prob_q(q_val).mean()))
    return history
