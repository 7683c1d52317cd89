"""Distributions used by the inverse dynamics model."""
from __future__ import annotations

import torch
from torch import distributions as D


class GaussianMixture(D.MixtureSameFamily):
    """A mixture of ``K`` diagonal Gaussians over an action vector.

    Built from the three tensors a mixture density network outputs, so that it can be the
    ``distribution_class`` of a :class:`~tensordict.nn.ProbabilisticTensorDictModule`.

    Args:
        logits (torch.Tensor): unnormalised component weights, shape ``[*B, K]``.
        loc (torch.Tensor): component means, shape ``[*B, K, A]``.
        scale (torch.Tensor): component standard deviations, shape ``[*B, K, A]``.

    Examples:
        >>> import torch
        >>> d = GaussianMixture(torch.zeros(5, 2), torch.randn(5, 2, 3), torch.ones(5, 2, 3))
        >>> d.sample().shape, d.log_prob(torch.zeros(5, 3)).shape
        (torch.Size([5, 3]), torch.Size([5]))
    """

    def __init__(self, logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> None:
        components = D.Independent(D.Normal(loc, scale), 1)
        super().__init__(D.Categorical(logits=logits), components, validate_args=False)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """Mean of the most probable component (the mixture's mean can fall between modes)."""
        best = self.mixture_distribution.logits.argmax(-1, keepdim=True)
        loc = self.component_distribution.base_dist.loc
        index = best.unsqueeze(-1).expand(*best.shape, loc.shape[-1])
        return loc.gather(-2, index).squeeze(-2)
