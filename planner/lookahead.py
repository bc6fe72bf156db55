"""Fantasy beliefs for the tree search, cheap enough for every node (Algorithm MCTS line 19,
"the most expensive operation being the belief update").

A node of the tree is the root belief conditioned on fantasy observations along the path
that leads to it. Refitting, or even a block update of the n-point GP, at every node costs
O(n^2) per node. Instead, each candidate trajectory's sample points P are projected once
on the root factor, V_P = W k(X, P) with W = L^-1 (O(n^2 m), shared by every node that
flies that trajectory), after which the root posterior covariance between any two blocks is
  S(P, Q) = k(P, Q) - V_P^T V_Q                      (R&W Eq. 2.24, O(n m^2)),
and conditioning on a path F of f fantasy points is a small f x f problem:
  var(P | F)  = diag S(P, P) - |A|^2,  A = W_F S(F, P),  W_F = chol(S(F, F) + s2 I)^-1.
W_F grows by the same block rule as the GP's own factor (see planner/gp.py). X and W are
the belief's `Factor`: the observations and L^-1 for the exact GP (or its local posterior,
planner/local.py), the inducing points and their factor for a sparse map.

Fantasy observations equal to the posterior mean leave the mean and its gradient unchanged
and shrink only the variance. Sampled fantasies y_P ~ N(mean(P|F), S(P,P|F) + s2 I) are
drawn through the same Cholesky block: with z = W_F (y_F - mean(F)),
  mean(P | F) = mean(P) + A^T z,   and the new block of z is just the standard normal draw,
  grad mean(P | F) = grad mean(P) + dS(P, F) W_F^T z,  dS = grad_x k - G_P^T V_F,
  G_P = W dk(X, P)/dP (precomputed only in that mode).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.gp import GaussianProcess, Posterior
from planner.reward import check_reward_options, point_rewards, reward_units

FANTASIES = ("mean", "sample")


@dataclass(frozen=True)
class Block:
    """One trajectory's sample points projected on the root belief.

    points: (m, 2) metres. V: W k(X, P), (n, m). mean, grad: root posterior mean (m,) and
    its gradient (m, 2). S: root posterior covariance among the points, (m, m).
    G: W dk(X, P)/dP per input dimension, (2, n, m), or None when not needed.
    """

    uid: int
    points: np.ndarray
    V: np.ndarray
    mean: np.ndarray
    grad: np.ndarray
    S: np.ndarray
    G: np.ndarray | None


@dataclass(frozen=True)
class PathBelief:
    """The root belief conditioned on the fantasies of `blocks` (in flight order).

    W: inverse Cholesky factor of S(F, F) + noise I over all f fantasy points, (f, f).
    z: W (y_F - mean(F)), the whitened fantasy residuals, (f,) (zeros for mean fantasies).
    """

    blocks: tuple[Block, ...]
    W: np.ndarray
    z: np.ndarray

    @property
    def size(self) -> int:
        return len(self.z)


class Lookahead:
    """The root belief of one planning step and the fantasies of its tree search.

    gp: the belief (read, never modified): a GaussianProcess, or any belief with `factor()`
        and the prior mean (planner/sparse.py). kappa, kind, sigma, units: the reward
    (planner.reward; units "paper" or "kernel", the latter read from gp's kernel).
    fantasy: "mean" (observations equal to the posterior mean) or "sample" (drawn from the
    posterior with the Generator given to `step`).
    """

    def __init__(self, gp: GaussianProcess, kappa: float, kind: str = "bopomdp",
                 sigma: str = "std", fantasy: str = "mean", units: str = "paper") -> None:
        check_reward_options(kind, sigma)
        self.units = reward_units(gp.kernel, units, sigma)
        if fantasy not in FANTASIES:
            raise ValueError(f"fantasy must be one of {', '.join(FANTASIES)}, got {fantasy!r}")
        self.gp = gp
        self.kernel = gp.kernel
        self.kappa, self.kind, self.sigma, self.fantasy = float(kappa), kind, sigma, fantasy
        self.noise_var = gp.noise_var
        self._sampled = fantasy == "sample"
        self._need_G = self._sampled and kind == "bopomdp"
        factor = gp.factor()  # the belief's basis Z: observations, or inducing points
        self._X = np.array(factor.basis)
        self._W = factor.W
        self._alpha = factor.alpha
        self._blocks: dict[object, Block] = {}
        self._cross: dict[tuple[int, int], np.ndarray] = {}
        self._cross_grad: dict[tuple[int, int], np.ndarray] = {}
        self.root = PathBelief((), np.zeros((0, 0)), np.zeros(0))

    # --- blocks ------------------------------------------------------------------------
    def blocks(self, keys: list, points: list[np.ndarray]) -> list[Block]:
        """The blocks of several trajectories (cached by key), projected in one product."""
        missing = [i for i, k in enumerate(keys) if k not in self._blocks]
        if missing:
            P = np.vstack([points[i] for i in missing])
            sizes = [len(points[i]) for i in missing]
            n = len(self._X)
            if n:
                Kp, grad = self.kernel.cov_and_grad_dot(P, self._X, self._alpha)  # (M, n)
                grad = grad + self.gp.prior_slope
                V = self._W @ Kp.T
                mean = self.gp.mean_function(P) + Kp @ self._alpha
                G = None
                if self._need_G:
                    dK = self.kernel.grad_x(P, self._X)  # (M, n, 2)
                    G = np.stack([self._W @ dK[:, :, d].T for d in range(2)])
            else:
                V = np.zeros((0, len(P)))
                mean = self.gp.mean_function(P)
                grad = np.broadcast_to(self.gp.prior_slope, P.shape).copy()
                G = np.zeros((2, 0, len(P))) if self._need_G else None
            start = 0
            for i, m in zip(missing, sizes, strict=True):
                sl = slice(start, start + m)
                Pi = P[sl]
                S = self.kernel(Pi) - V[:, sl].T @ V[:, sl]
                block = Block(len(self._blocks), Pi, np.ascontiguousarray(V[:, sl]), mean[sl],
                              grad[sl], S, None if G is None else np.ascontiguousarray(G[:, :, sl]))
                self._blocks[keys[i]] = block
                start += m
        return [self._blocks[k] for k in keys]

    def block(self, key, points: np.ndarray) -> Block:
        return self.blocks([key], [points])[0]

    def _S(self, a: Block, b: Block) -> np.ndarray:
        """Root posterior covariance S(a, b), (ma, mb), cached."""
        key = (a.uid, b.uid)
        out = self._cross.get(key)
        if out is None:
            out = self.kernel(a.points, b.points) - a.V.T @ b.V
            self._cross[key] = out
        return out

    def _dS(self, p: Block, b: Block) -> np.ndarray:
        """Gradient of S(x, b) with respect to x at p's points: (2, mp, mb), cached."""
        key = (p.uid, b.uid)
        out = self._cross_grad.get(key)
        if out is None:
            dk = np.moveaxis(self.kernel.grad_x(p.points, b.points), -1, 0)  # (2, mp, mb)
            out = dk - np.einsum("dnm,nk->dmk", p.G, b.V)
            self._cross_grad[key] = out
        return out

    # --- one fantasy step --------------------------------------------------------------
    def _condition(self, path: PathBelief, block: Block):
        """mean (m,), var (m,), grad mean (m, 2) of the block's points under the path's
        fantasy belief, and A = W_F S(F, P) (f, m), or None for the root."""
        if not path.size:
            return block.mean, np.diag(block.S).copy(), block.grad, None
        S_FP = np.vstack([self._S(b, block) for b in path.blocks])  # (f, m)
        A = path.W @ S_FP
        var = np.maximum(np.diag(block.S) - np.einsum("ij,ij->j", A, A), 0.0)
        mean, grad = block.mean, block.grad
        if self._sampled:
            mean = mean + A.T @ path.z
            if self._need_G:
                w = path.W.T @ path.z
                dS = np.concatenate([self._dS(block, b) for b in path.blocks], axis=2)
                grad = grad + (dS @ w).T
        return mean, var, grad, A

    def posterior(self, path: PathBelief, block: Block) -> Posterior:
        """The fantasy belief of `path` at the block's points. In "sample" mode with reward
        "ucb" or "explorer", the mean gradient is not tracked and stays the root's."""
        mean, var, grad, _ = self._condition(path, block)
        return Posterior(mean, var, grad)

    def step(self, path: PathBelief, block: Block, rng: np.random.Generator | None = None,
             extend: bool = True) -> tuple[float, PathBelief | None]:
        """The reward of flying `block` from `path` (Eq. traj_val_belief under the fantasy
        belief), and the path extended by the block's fantasy (None when extend=False)."""
        mean, var, grad, A = self._condition(path, block)
        reward = float(np.sum(point_rewards(mean, var, grad, self.kappa, self.kind, self.sigma,
                                          self.units)))
        if not extend:
            return reward, None
        return reward, self._extend(path, block, A, rng)

    def _extend(self, path: PathBelief, block: Block, A: np.ndarray | None,
                rng: np.random.Generator | None) -> PathBelief:
        """The path extended by the block's fantasy, A = W_F S(F, P) (None at the root)."""
        m = len(block.points)
        S22 = block.S + self.noise_var * np.eye(m)
        if A is not None:
            S22 = S22 - A.T @ A
        L22 = self.gp.cholesky(0.5 * (S22 + S22.T))
        W22 = np.linalg.inv(L22)
        f = path.size
        W = np.zeros((f + m, f + m))
        if f:
            W[:f, :f] = path.W
            W[f:, :f] = -W22 @ (A.T @ path.W)
        W[f:, f:] = W22
        if self._sampled:
            if rng is None:
                raise ValueError("sampled fantasies need a Generator")
            z = np.concatenate([path.z, rng.standard_normal(m)])
        else:
            z = np.zeros(f + m)
        return PathBelief(path.blocks + (block,), W, z)

    def steps(self, path: PathBelief, blocks: list[Block], rng: np.random.Generator | None = None,
              extend: bool = True) -> list[tuple[float, PathBelief | None]]:
        """`step` of each of `blocks` from the same `path` (the first visits of a batch of a
        node's children, planner/bo_mcts.py), their conditioning in one product: the cross
        covariance S(F, P) = k(F, P) - V_F^T V_P of the path's fantasy points F with all
        the blocks' points at once, then A = W_F S(F, P), the variances and the rewards
        over the stacked points. Each block's extension is its own m x m factor, as in
        `step`; sampled fantasies draw each block's normals in the blocks' order, as
        successive `step` calls would. Equal to those calls up to rounding (the products'
        summation order differs: tests/test_bo_mcts.py)."""
        if not blocks:
            return []
        sizes = [len(b.points) for b in blocks]
        cuts = np.cumsum(sizes)[:-1]
        mean = np.concatenate([b.mean for b in blocks])
        var = np.concatenate([np.diag(b.S) for b in blocks])
        grad = np.vstack([b.grad for b in blocks])
        A_all = None
        if path.size:
            F = np.vstack([b.points for b in path.blocks])
            VF = np.hstack([b.V for b in path.blocks])
            P = np.vstack([b.points for b in blocks])
            VP = np.hstack([b.V for b in blocks])
            A_all = path.W @ (self.kernel(F, P) - VF.T @ VP)  # (f, M)
            var = np.maximum(var - np.einsum("ij,ij->j", A_all, A_all), 0.0)
            if self._sampled:
                mean = mean + A_all.T @ path.z
                if self._need_G:
                    w = path.W.T @ path.z
                    grad = grad + np.vstack([
                        (np.concatenate([self._dS(b, pb) for pb in path.blocks], axis=2) @ w).T
                        for b in blocks])
        rewards = point_rewards(mean, var, grad, self.kappa, self.kind, self.sigma, self.units)
        As = [None] * len(blocks) if A_all is None else np.split(A_all, cuts, axis=1)
        return [(float(np.sum(r)), self._extend(path, b, A, rng) if extend else None)
                for b, r, A in zip(blocks, np.split(rewards, cuts), As, strict=True)]

    def fantasy_observations(self, path: PathBelief) -> tuple[np.ndarray, np.ndarray]:
        """The fantasy points (f, 2) and observations (f,) a path assumes: y_F = mean(F) +
        L_F z with L_F = W_F^-1 (for tests and visualisation)."""
        if not path.size:
            return np.zeros((0, 2)), np.zeros(0)
        X = np.vstack([b.points for b in path.blocks])
        mean = np.concatenate([b.mean for b in path.blocks])
        return X, mean + np.linalg.solve(path.W, path.z)
