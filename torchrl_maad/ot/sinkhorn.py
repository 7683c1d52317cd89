"""Batched entropic optimal transport (Sinkhorn-Knopp) in torch, with POT as reference.

The solver follows POT's ``ot.sinkhorn(a, b, M, reg, method="sinkhorn")`` iteration for
iteration: it starts from the scalings ``u = 1/n`` (``v`` is not used before its first
update), and every iteration first updates ``v = b / (K^T u)`` and then ``u = a / (K v)``
with ``K = exp(-M / reg)``. The plan is ``diag(u) K diag(v)``. Because ``u`` is updated
last, the row marginal ``P 1 = a`` holds to rounding after any number of iterations,
while the column marginal ``P^T 1 ~ b`` is only approached as the iterations go on.

Unlike POT we run a fixed number of iterations (no convergence check). POT only checks its
stopping criterion every tenth iteration and stops when the column-marginal error is
``< stopThr``; calling it with ``stopThr=0`` therefore runs exactly ``numItermax``
iterations, which is what :func:`ot_rewards` does for ``backend="pot"``.

``log_domain`` chooses how the (mathematically identical) iterates are computed:

* ``True``: the potentials ``log u`` and ``log v`` are updated with ``logsumexp``;
  nothing can under- or overflow, whatever the cost range, ``reg`` or dtype (float32
  included).
* ``False``: the standard-domain matrix-vector iteration, about ten times cheaper per
  iteration. The kernel is built from the cost shifted by its minimum (a constant factor
  that the scalings absorb; the plan is unchanged), so it lies in ``[exp(-range / reg), 1]``.
  In float64 this is safe while ``range / reg`` stays well below ~700 (``exp(-745)``
  underflows); with cosine costs (range <= 2) and ``reg=0.01`` the ratio is at most 200.
* ``None`` (auto): the standard domain when computing in float64 and ``range / reg <= 300``
  for every problem of the batch, the log domain otherwise; should the standard-domain
  scalings come out non-finite anyway, the call is redone in the log domain.

Only the iterations are a Python loop: each one is a few batched kernels (two batched
matrix-vector products and two divisions, into preallocated buffers, in the standard
domain) over all problems at once, on the device of the cost.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["METRICS", "cost_matrix", "sinkhorn", "ot_rewards"]

#: Cost metrics understood by :func:`cost_matrix`.
METRICS = ("cosine", "euclidean", "sqeuclidean")

# Largest ``(max C - min C) / reg`` for which the auto mode uses the standard domain in
# float64. The scalings then stay within about exp(+-300) ~ 1e+-130, far from the float64
# limits (~1e+-308).
_MAX_STANDARD_RANGE = 300.0


def cost_matrix(x: Tensor, y: Tensor, metric: str = "cosine", eps: float = 1e-8) -> Tensor:
    """Pairwise cost between two point clouds, batched over leading dimensions.

    Args:
        x: points ``[..., n, d]``.
        y: points ``[..., m, d]``; leading dimensions broadcast against those of ``x``.
        metric: ``"cosine"`` (``1 - cos(x_i, y_j)``, in ``[0, 2]``; a zero vector has cost
            1 to everything), ``"euclidean"`` (``||x_i - y_j||_2``) or ``"sqeuclidean"``
            (``||x_i - y_j||_2^2``).
        eps: lower bound on the norms for the cosine metric (avoids dividing by zero).

    Returns:
        The cost ``[..., n, m]`` in the promoted floating dtype of ``x`` and ``y``, on their
        device.

    Raises:
        ValueError: for inputs with fewer than two dimensions, mismatched point dimensions,
            non-broadcastable leading dimensions or an unknown metric.

    Example:
        >>> x = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
        >>> cost_matrix(x, -x)
        tensor([[2., 1.],
                [1., 2.]])
        >>> cost_matrix(x, x, metric="sqeuclidean")
        tensor([[0., 2.],
                [2., 0.]])
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
    if x.ndim < 2 or y.ndim < 2:
        raise ValueError(
            f"x and y must be [..., n, d] and [..., m, d], got shapes {tuple(x.shape)} "
            f"and {tuple(y.shape)}"
        )
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(
            f"x and y must have the same point dimension, got {x.shape[-1]} and {y.shape[-1]}"
        )
    try:
        torch.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            f"leading dimensions of x {tuple(x.shape[:-2])} and y {tuple(y.shape[:-2])} "
            "do not broadcast"
        ) from err
    dtype = torch.result_type(x, y)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    x, y = x.to(dtype), y.to(dtype)

    if metric == "cosine":
        xn = x / x.norm(dim=-1, keepdim=True).clamp_min(eps)
        neg_yn = y / y.norm(dim=-1, keepdim=True).clamp_min(eps).neg_()
        # 1 - cos computed as (-cos) + 1 in place: the [..., n, m] product can be large
        return torch.matmul(xn, neg_yn.mT).add_(1.0).clamp_(0.0, 2.0)
    sq = torch.matmul(x, y.mT).mul_(-2.0)
    sq.add_(x.square().sum(-1).unsqueeze(-1)).add_(y.square().sum(-1).unsqueeze(-2)).clamp_min_(0.0)
    return sq if metric == "sqeuclidean" else sq.sqrt_()


def _check_marginal(w: Tensor | None, size: int, batch: torch.Size, name: str) -> None:
    if w is None:
        return
    if w.ndim < 1 or w.shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}], got {tuple(w.shape)}")
    try:
        torch.broadcast_shapes(w.shape[:-1], batch)
    except RuntimeError as err:
        raise ValueError(
            f"leading dimensions of {name} {tuple(w.shape[:-1])} do not broadcast with the "
            f"cost's {tuple(batch)}"
        ) from err
    if bool((w < 0).any()) or not bool(torch.isfinite(w).all()):
        raise ValueError(f"{name} must be finite and non-negative")


class _Solution(NamedTuple):
    """Scalings of a solved batch ``[B, n, m]``: ``P = diag(u) K diag(v)``.

    In the standard domain ``left = u [B, n]``, ``core = K`` and ``right = v [B, m]``; in
    the log domain they are ``log u``, ``-C / reg`` and ``log v``. ``core`` is a fresh
    buffer that the consumers below overwrite.
    """

    log: bool
    left: Tensor
    core: Tensor
    right: Tensor

    def plan(self) -> Tensor:
        """The plan ``[B, n, m]``, built in place in ``core``."""
        if self.log:
            return self.core.add_(self.left.unsqueeze(-1)).add_(self.right.unsqueeze(-2)).exp_()
        return self.core.mul_(self.left.unsqueeze(-1)).mul_(self.right.unsqueeze(-2))

    def transport_cost(self, cost: Tensor) -> Tensor:
        """``sum_j P_ij C_ij`` as ``[B, n]`` (``core`` is overwritten)."""
        if self.log:
            return self.plan().mul_(cost).sum(-1)
        # u_i sum_j (K o C)_ij v_j: two passes over [B, n, m] instead of four
        weighted = self.core.mul_(cost)
        return torch.bmm(self.right.unsqueeze(-2), weighted.mT).squeeze(-2).mul_(self.left)


def _initial_u(a: Tensor) -> Tensor:
    """POT's start ``u = 1/n``, restricted to the support of ``a``.

    Rows of zero mass (padding) start at 0, so a padded problem follows exactly the iterates of
    the unpadded one; without zeros this is POT's initialisation.
    """
    support = a > 0
    return support.to(a.dtype) / support.sum(-1, keepdim=True).to(a.dtype)


def _standard_iterations(
    cost: Tensor, cost_min: Tensor, reg: float, num_iters: int, a: Tensor, b: Tensor
) -> _Solution:
    """Standard-domain iterations on ``[B, n, m]`` (``cost_min``: ``[B]`` minima)."""
    nb, n, m = cost.shape
    # Row-vector layout, buffers allocated once: each update is one [B, 1, .] x [B, ., .]
    # product and one division, written in place.
    u = _initial_u(a).unsqueeze(-2)
    v = torch.full((nb, 1, m), 1.0 / m, dtype=cost.dtype, device=cost.device)
    ktu = torch.empty_like(v)
    kv = torch.empty_like(u)
    a_row, b_row = a.unsqueeze(-2), b.unsqueeze(-2)
    # K = exp(-(C - min C) / reg) = exp(min C / reg - C / reg): one fused pass, then exp.
    shift = (cost_min / reg).view(nb, 1, 1)
    kernel = torch.sub(shift, cost, alpha=1.0 / reg).exp_()
    kernel_t = kernel.mT  # a view: v^T K^T is as fast as u^T K (transposed GEMM)
    for _ in range(num_iters):
        torch.bmm(u, kernel, out=ktu)  # (K^T u)^T
        torch.div(b_row, ktu, out=v)  # v = b / K^T u
        torch.bmm(v, kernel_t, out=kv)  # (K v)^T
        torch.div(a_row, kv, out=u)  # u = a / K v
    return _Solution(False, u.view(nb, n), kernel, v.view(nb, m))


def _log_iterations(cost: Tensor, reg: float, num_iters: int, a: Tensor, b: Tensor) -> _Solution:
    """Log-domain iterations on ``[B, n, m]``: the same iterates, on ``log u`` and ``log v``."""
    nb, n, m = cost.shape
    scaled = cost / -reg
    log_a, log_b = a.log(), b.log()  # zero mass -> -inf, which logsumexp handles
    log_u = _initial_u(a).log()
    log_v = torch.full((nb, m), -math.log(m), dtype=cost.dtype, device=cost.device)
    for _ in range(num_iters):
        log_v = log_b - torch.logsumexp(scaled + log_u.unsqueeze(-1), dim=-2)
        log_u = log_a - torch.logsumexp(scaled + log_v.unsqueeze(-2), dim=-1)
    return _Solution(True, log_u, scaled, log_v)


def _solve(
    cost: Tensor,
    reg: float,
    num_iters: int,
    a: Tensor | None,
    b: Tensor | None,
    log_domain: bool | None,
    dtype: torch.dtype,
) -> tuple[_Solution, Tensor, torch.Size]:
    """Validates and solves; returns the solution, the cost ``[B, n, m]`` in ``dtype`` and
    the batch shape ``[...]`` (``B`` = its number of elements)."""
    if not isinstance(cost, Tensor) or cost.ndim < 2:
        shape = tuple(cost.shape) if isinstance(cost, Tensor) else type(cost).__name__
        raise ValueError(f"cost must be a tensor of shape [..., n, m], got {shape}")
    n, m = cost.shape[-2:]
    if n == 0 or m == 0:
        raise ValueError(f"cost must have at least one row and one column, got {tuple(cost.shape)}")
    if isinstance(reg, Tensor):
        reg = float(reg)
    valid_reg = isinstance(reg, (int, float)) and not isinstance(reg, bool)
    if not (valid_reg and math.isfinite(reg) and reg > 0):
        raise ValueError(f"reg must be a positive finite number, got {reg!r}")
    reg = float(reg)
    if isinstance(num_iters, bool) or not isinstance(num_iters, (int, np.integer)) or num_iters < 0:
        raise ValueError(f"num_iters must be a non-negative integer, got {num_iters!r}")
    num_iters = int(num_iters)
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(f"dtype must be a floating-point torch dtype, got {dtype!r}")
    if log_domain not in (True, False, None):
        raise ValueError(f"log_domain must be True, False or None, got {log_domain!r}")
    _check_marginal(a, n, cost.shape[:-2], "a")
    _check_marginal(b, m, cost.shape[:-2], "b")

    batch = torch.broadcast_shapes(
        cost.shape[:-2],
        a.shape[:-1] if a is not None else torch.Size(),
        b.shape[:-1] if b is not None else torch.Size(),
    )
    c3 = cost.to(dtype).expand(*batch, n, m).reshape(-1, n, m)
    a2 = (c3.new_full((n,), 1.0 / n) if a is None else a.to(c3)).expand(*batch, n).reshape(-1, n)
    b2 = (c3.new_full((m,), 1.0 / m) if b is None else b.to(c3)).expand(*batch, m).reshape(-1, m)
    # per-problem extremes: a finiteness check (NaN and inf propagate) and the kernel shift
    c_min, c_max = c3.amin(dim=(-2, -1)), c3.amax(dim=(-2, -1))
    if not (bool(torch.isfinite(c_min).all()) and bool(torch.isfinite(c_max).all())):
        raise ValueError("cost must be finite")

    if num_iters == 0:
        # POT's plan is then exp(-C / reg) / (n m): no iteration absorbs the kernel shift
        # of the standard domain, so build it from the (unshifted) log-domain potentials.
        log_domain = True
    if log_domain is None:
        spread = float((c_max - c_min).max()) / reg
        if dtype == torch.float64 and spread <= _MAX_STANDARD_RANGE:
            sol = _standard_iterations(c3, c_min, reg, num_iters, a2, b2)
            if bool(torch.isfinite(sol.left).all()) and bool(torch.isfinite(sol.right).all()):
                return sol, c3, batch
        log_domain = True  # unsafe range or dtype, or the scalings over/underflowed
    if log_domain:
        return _log_iterations(c3, reg, num_iters, a2, b2), c3, batch
    return _standard_iterations(c3, c_min, reg, num_iters, a2, b2), c3, batch


def sinkhorn(
    cost: Tensor,
    reg: float = 0.01,
    num_iters: int = 100,
    a: Tensor | None = None,
    b: Tensor | None = None,
    *,
    log_domain: bool | None = True,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Entropic OT plan after a fixed number of Sinkhorn iterations, batched.

    Reproduces ``ot.sinkhorn(a, b, cost, reg, method="sinkhorn", numItermax=num_iters,
    stopThr=0)`` (same initialisation and update order, see the module docstring) for
    every problem of the batch at once; only the loop over iterations is in Python.

    Args:
        cost: cost matrices ``[..., n, m]``; must be finite.
        reg: entropic regularisation (``epsilon``), > 0.
        num_iters: number of iterations (each updates ``v`` then ``u``), >= 0.
        a: source weights ``[..., n]`` (non-negative; broadcast over the batch);
            uniform ``1/n`` if ``None``. Zero weights are allowed (e.g. padding).
        b: target weights ``[..., m]``; uniform ``1/m`` if ``None``. ``a`` and ``b`` should
            carry the same total mass (not checked).
        log_domain: ``True`` for logsumexp updates of the potentials (safe for any cost
            range and dtype), ``False`` for the standard-domain iteration (about ten times
            faster; safe in float64 while ``(max C - min C) / reg`` is a few hundred at
            most), ``None`` to choose automatically (see the module docstring).
        dtype: dtype of all computations and of the returned plan.

    Returns:
        The transport plan ``[..., n, m]`` in ``dtype`` on ``cost``'s device, not
        differentiable (computed under ``torch.no_grad``). Its row sums equal ``a`` (to
        rounding) after any ``num_iters >= 1``; its column sums converge to ``b`` as
        ``num_iters`` grows.

    Raises:
        ValueError: for a cost that is not ``[..., n, m]`` or not finite, ``reg <= 0``,
            a negative or non-integer ``num_iters``, marginals of the wrong shape or with
            negative entries, or a non-floating ``dtype``.

    Example:
        >>> cost = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
        >>> plan = sinkhorn(cost, reg=0.1, num_iters=50)
        >>> plan.dtype
        torch.float64
        >>> plan.sum(-1)
        tensor([0.5000, 0.5000], dtype=torch.float64)
        >>> bool(plan[0, 0] > 0.49)
        True
    """
    with torch.no_grad():
        sol, _, batch = _solve(cost, reg, num_iters, a, b, log_domain, dtype)
        return sol.plan().view(*batch, *cost.shape[-2:])


def _uniform_weights(
    lengths: Tensor | Sequence[int] | None, batch: int | None, size: int, like: Tensor, name: str
) -> Tensor | None:
    """Uniform weights over the first ``lengths[k]`` points, zero on the padding."""
    if lengths is None:
        return None
    lengths = torch.as_tensor(lengths, device=like.device).reshape(-1)
    expected = 1 if batch is None else batch
    if lengths.numel() != expected or lengths.dtype.is_floating_point:
        raise ValueError(f"{name} must hold {expected} integer length(s), got {lengths.tolist()}")
    if bool((lengths < 1).any()) or bool((lengths > size).any()):
        raise ValueError(f"{name} must lie in [1, {size}], got {lengths.tolist()}")
    steps = torch.arange(size, device=like.device)
    mask = steps < lengths.unsqueeze(-1)
    weights = mask.to(like.dtype) / lengths.unsqueeze(-1).to(like.dtype)
    return weights if batch is not None else weights.squeeze(0)


def ot_rewards(
    agent: Tensor,
    experts: Tensor,
    *,
    reg: float = 0.01,
    num_iters: int = 100,
    metric: str = "cosine",
    backend: str = "torch",
    scale: float = 1.0,
    agent_lengths: Tensor | Sequence[int] | None = None,
    expert_lengths: Tensor | Sequence[int] | None = None,
    log_domain: bool | None = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Per-step optimal-transport rewards of agent trajectories against expert demos.

    For every (episode, demo) pair, the Sinkhorn plan ``P`` between the agent states and
    the demo states (uniform weights, cost ``C`` from :func:`cost_matrix`) gives the reward
    ``r_i = -scale * sum_j P_ij C_ij`` of agent step ``i``.

    Args:
        agent: agent states ``[n, d]`` (one episode) or ``[B, n, d]`` (``B`` episodes).
        experts: demo states ``[E, m, d]``; all demos are padded to one length ``m``.
        reg: entropic regularisation, > 0.
        num_iters: Sinkhorn iterations (POT's ``numItermax`` with ``stopThr=0``).
        metric: cost metric, see :func:`cost_matrix`.
        backend: ``"torch"`` (all pairs in one batched solve, on the inputs' device) or
            ``"pot"`` (a float64 loop of ``ot.dist`` + ``ot.sinkhorn`` over pairs: the
            reference implementation).
        scale: reward scale.
        agent_lengths: optional true lengths of the episodes (``B`` integers, or one for a
            2-D ``agent``); steps past an episode's length get zero weight and zero reward.
        expert_lengths: optional true lengths of the ``E`` demos; padded demo steps get
            zero weight.
        log_domain: solver domain for the torch backend, see :func:`sinkhorn` (default
            automatic: standard domain in float64 when safe).
        dtype: computation dtype of the torch backend (the POT backend is float64).

    Returns:
        Rewards ``[E, n]`` (2-D ``agent``) or ``[B, E, n]``, in the promoted floating dtype
        of ``agent`` and ``experts``, on ``agent``'s device; not differentiable.

    Raises:
        ValueError: for inputs of the wrong rank or point dimension, bad lengths, an unknown
            metric or backend, or invalid solver hyperparameters.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> agent = torch.randn(30, 11, generator=g)
        >>> experts = torch.randn(4, 25, 11, generator=g)
        >>> r = ot_rewards(agent, experts)
        >>> r.shape
        torch.Size([4, 30])
        >>> bool((r <= 0).all())
        True
    """
    if backend not in ("torch", "pot"):
        raise ValueError(f"unknown backend {backend!r}; expected 'torch' or 'pot'")
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
    if agent.ndim not in (2, 3):
        raise ValueError(f"agent must be [n, d] or [B, n, d], got {tuple(agent.shape)}")
    if experts.ndim != 3:
        raise ValueError(f"experts must be [E, m, d], got {tuple(experts.shape)}")
    if agent.shape[-1] != experts.shape[-1]:
        raise ValueError(
            f"agent and experts must have the same state dimension, got {agent.shape[-1]} "
            f"and {experts.shape[-1]}"
        )
    out_dtype = torch.result_type(agent, experts)
    if not out_dtype.is_floating_point:
        out_dtype = torch.get_default_dtype()
    n, m = agent.shape[-2], experts.shape[-2]
    num_eps = agent.shape[0] if agent.ndim == 3 else None
    ref = torch.empty((), dtype=torch.float64, device=agent.device)
    a = _uniform_weights(agent_lengths, num_eps, n, ref, "agent_lengths")
    b = _uniform_weights(expert_lengths, experts.shape[0], m, ref, "expert_lengths")

    if backend == "pot":
        return _pot_rewards(agent, experts, a, b, reg, num_iters, metric, scale).to(
            device=agent.device, dtype=out_dtype
        )

    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(f"dtype must be a floating-point torch dtype, got {dtype!r}")
    if a is not None:
        a = a.unsqueeze(-2)  # [B, 1, n] or [1, n]: the same weights for every demo
    with torch.no_grad():
        # the cost is computed in the solver's dtype (float64 by default), like POT's
        cost = cost_matrix(
            agent.to(dtype).unsqueeze(-3), experts.to(agent.device, dtype), metric=metric
        )
        sol, cost, batch = _solve(cost, reg, num_iters, a, b, log_domain, dtype)
        rewards = sol.transport_cost(cost).mul_(-scale)
    return rewards.view(*batch, n).to(out_dtype)


def _pot_rewards(
    agent: Tensor,
    experts: Tensor,
    a: Tensor | None,
    b: Tensor | None,
    reg: float,
    num_iters: int,
    metric: str,
    scale: float,
) -> Tensor:
    """Reference rewards: one ``ot.dist`` + ``ot.sinkhorn`` call per pair, in float64 numpy."""
    import ot  # POT

    if not (isinstance(reg, (int, float)) and math.isfinite(reg) and reg > 0):
        raise ValueError(f"reg must be a positive finite number, got {reg!r}")
    episodes = agent.detach().to("cpu", torch.float64).numpy()
    demos = experts.detach().to("cpu", torch.float64).numpy()
    squeeze = episodes.ndim == 2
    if squeeze:
        episodes = episodes[None]
    n, m = episodes.shape[1], demos.shape[1]
    len_a = [n] * len(episodes) if a is None else (a > 0).reshape(-1, n).sum(-1).tolist()
    len_b = [m] * len(demos) if b is None else (b > 0).sum(-1).tolist()
    out = np.zeros((len(episodes), len(demos), n))
    for i, (x, na) in enumerate(zip(episodes, len_a)):
        for j, (y, nb) in enumerate(zip(demos, len_b)):
            x_i, y_j = x[:na], y[:nb]
            cost = ot.dist(x_i, y_j, metric=metric)
            plan = ot.sinkhorn(
                np.full(na, 1.0 / na),
                np.full(nb, 1.0 / nb),
                cost,
                reg,
                method="sinkhorn",
                numItermax=int(num_iters),
                stopThr=0.0,  # POT stops when err < stopThr: never, so all iterations run
                warn=False,
            )
            out[i, j, :na] = -scale * (plan * cost).sum(-1)
    rewards = torch.from_numpy(out)
    return rewards[0] if squeeze else rewards
