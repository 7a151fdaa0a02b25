"""E_shape: GMM priors over body and face shape (paper appendix, "Energy Terms").

* Body phenotypes (β[:6]: gender, age, muscle, weight, height, proportions): a full-covariance
  GMM (scikit-learn) fitted to samples of Anny's own population model
  (``anny.shape_distribution.SimpleShapeDistribution``: uniform morphological age 0-90 years,
  uniform gender, age-conditioned Beta distributions of height, weight, muscle and proportions
  calibrated on WHO growth data).
* Local changes (β[6:], γ face, ζ hands): no population data exists for MakeHuman's local
  targets, so each is a broad zero-mean Gaussian of std ``LOCAL_CHANGE_STD`` (a one-component
  GMM with isotropic covariance): it pulls unobserved local changes back to the average body.
* Every entry also gets the quartic barrier to its range ([0, 1] phenotypes, [-1, 1] local changes).

E_shape = E_body_shape + E_face_shape (+ the hand term), each a negative log-density.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import torch

from holocap.prior.expression import quartic_barrier
from holocap.prior.pose import FILE_VERSION, PRIOR_DIR, PriorFileError, _load_checked, _save_atomic

SHAPE_FORMAT = "holocap.shape_prior"
DEFAULT_SHAPE_PRIOR = PRIOR_DIR / "shape_prior.pt"
LOCAL_CHANGE_STD = 0.4
NUM_PHENOTYPES = 6


def gmm_log_prob(x: torch.Tensor, weights: torch.Tensor, means: torch.Tensor, precision_chol: torch.Tensor) -> torch.Tensor:
    """log Σ_i w_i N(x | μ_i, Σ_i) for x (N, D), with Σ_i^-1 = L_i L_iᵀ (scikit-learn's precisions_cholesky_)."""
    diff = x[:, None, :] - means[None]                                  # (N, G, D)
    projected = torch.einsum("ngd,gde->nge", diff, precision_chol)     # (N, G, D)
    log_det = torch.log(torch.diagonal(precision_chol, dim1=-2, dim2=-1)).sum(-1)  # (G,)
    dim = x.shape[-1]
    log_normal = -0.5 * (projected**2).sum(-1) + log_det - 0.5 * dim * math.log(2 * math.pi)
    return torch.logsumexp(log_normal + torch.log(weights), dim=1)


def _gaussian_nll(values: torch.Tensor, std: float) -> torch.Tensor:
    return 0.5 * (values / std) ** 2 + math.log(std * math.sqrt(2 * math.pi))


class ShapePrior(torch.nn.Module):
    """GMM over phenotypes plus zero-mean Gaussians over local changes, with range barriers."""

    def __init__(self, weights, means, precision_chol, local_change_std: float = LOCAL_CHANGE_STD,
                 metadata: dict | None = None) -> None:
        super().__init__()
        self.register_buffer("weights", torch.as_tensor(weights, dtype=torch.float32))
        self.register_buffer("means", torch.as_tensor(means, dtype=torch.float32))
        self.register_buffer("precision_chol", torch.as_tensor(precision_chol, dtype=torch.float32))
        self.local_change_std = local_change_std
        self.metadata = metadata or {}

    @classmethod
    def fit(cls, model, samples: int = 20000, components: int = 8, seed: int = 0) -> "ShapePrior":
        """Fit the phenotype GMM to ``samples`` draws from Anny's population model."""
        from anny.shape_distribution import SimpleShapeDistribution
        from sklearn.mixture import GaussianMixture

        torch.manual_seed(seed)
        distribution = SimpleShapeDistribution(model.anny)
        _, phenotypes = distribution.sample(samples)
        data = torch.stack([phenotypes[label] for label in model.phenotype_labels], dim=1).double().numpy()
        gmm = GaussianMixture(components, covariance_type="full", reg_covar=1e-4, random_state=seed).fit(data)
        return cls(gmm.weights_, gmm.means_, gmm.precisions_cholesky_,
                   metadata={"samples": samples, "components": components, "source": "anny SimpleShapeDistribution",
                             "phenotype_labels": list(model.phenotype_labels)})

    def phenotype_log_prob(self, phenotypes: torch.Tensor) -> torch.Tensor:
        """(N,) log p of phenotypes (N, 6)."""
        return gmm_log_prob(phenotypes.to(self.means), self.weights, self.means, self.precision_chol)

    def body_energy(self, body_shape: torch.Tensor) -> torch.Tensor:
        phenotypes, local = body_shape[..., :NUM_PHENOTYPES], body_shape[..., NUM_PHENOTYPES:]
        energy = -self.phenotype_log_prob(phenotypes.reshape(-1, NUM_PHENOTYPES)).reshape(phenotypes.shape[:-1])
        energy = energy + _gaussian_nll(local, self.local_change_std).sum(-1)
        return energy + quartic_barrier(phenotypes).sum(-1) + quartic_barrier(local, -1.0, 1.0).sum(-1)

    def local_energy(self, values: torch.Tensor) -> torch.Tensor:
        return _gaussian_nll(values, self.local_change_std).sum(-1) + quartic_barrier(values, -1.0, 1.0).sum(-1)

    def energy(self, params, hands: bool = True) -> torch.Tensor:
        """Scalar E_shape = E_body_shape(β) + E_face_shape(γ) (+ the hand-shape term for ζ)."""
        energy = self.body_energy(params.body_shape) + self.local_energy(params.face_shape)
        return energy + self.local_energy(params.hand_shape) if hands else energy

    def state(self) -> dict:
        return {"format": SHAPE_FORMAT, "version": FILE_VERSION, "weights": self.weights.clone(),
                "means": self.means.clone(), "precision_chol": self.precision_chol.clone(),
                "local_change_std": self.local_change_std, "metadata": dict(self.metadata)}

    def save(self, path: str | Path) -> None:
        _save_atomic(self.state(), Path(path))

    @classmethod
    def load(cls, path: str | Path) -> "ShapePrior":
        state = _load_checked(Path(path), SHAPE_FORMAT)
        try:
            return cls(state["weights"], state["means"], state["precision_chol"], float(state["local_change_std"]),
                       dict(state.get("metadata", {})))
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise PriorFileError(f"{path}: malformed shape prior ({error})") from error


def load_shape_prior(path: str | Path | None = None) -> ShapePrior:
    """The shipped shape prior; a single broad Gaussian on phenotypes (mean 0.5, std 0.3) with a
    warning if the file is missing or unreadable."""
    try:
        return ShapePrior.load(path or DEFAULT_SHAPE_PRIOR)
    except PriorFileError as error:
        warnings.warn(f"shape prior unavailable ({error}); using a broad Gaussian on phenotypes",
                      RuntimeWarning, stacklevel=2)
        precision = torch.eye(NUM_PHENOTYPES)[None] / 0.3
        return ShapePrior(torch.ones(1), torch.full((1, NUM_PHENOTYPES), 0.5), precision)
