"""Bayesian semantic fusion: per-cell class beliefs from a noisy segmenter, and their cost.

Per world cell ``g`` a class distribution is kept and updated with every point ``p`` that falls
into the cell, ``P_t(c|g) ∝ P(S_t = c | p) · P_{t-1}(c|g)``; the semantic cost of the cell is the
expected fragility ``M(g) = Σ_c P_t(c|g) φ(c)``. Products are sums of logs here, so long runs of
confident observations neither underflow nor produce NaN.

The segmenter is simulated: each point's true class goes through a confusion matrix (correct
with probability ``accuracy``, otherwise one of the other classes uniformly), and the point's
likelihood vector is the confusion column of the predicted class, ``P(S = pred | c)`` for every
class ``c``: the observation model a calibrated segmenter would report.
"""

from __future__ import annotations

import math

import torch

from semloco.geometry import MAP_RESOLUTION, MAP_WINDOW_RADIUS, heading_to_world
from semloco.perception.maps import DEFAULT_GRID, MapGrid


def _log_floor(dtype: torch.dtype) -> float:
    return math.log(torch.finfo(dtype).tiny)


def bayes_update_log(log_prior: torch.Tensor, log_likelihood: torch.Tensor) -> torch.Tensor:
    """Posterior log-probabilities ``log_softmax(log_prior + log_likelihood)``, ``[..., C]``.

    Inputs broadcast; ``-inf`` entries are raised to the log of the smallest normal float, so a
    row that rules out every class leaves the other factor unchanged instead of giving NaN.
    """
    if log_prior.shape[-1] != log_likelihood.shape[-1]:
        raise ValueError(
            f"log_prior and log_likelihood need the same class dim, got {log_prior.shape[-1]} "
            f"and {log_likelihood.shape[-1]}"
        )
    floor = _log_floor(torch.promote_types(log_prior.dtype, log_likelihood.dtype))
    joint = log_prior.clamp(min=floor) + log_likelihood.clamp(min=floor)
    return torch.log_softmax(joint, dim=-1)


def bayes_update(prior: torch.Tensor, likelihood: torch.Tensor) -> torch.Tensor:
    """Normalised posterior ``prior · likelihood / Σ_c prior · likelihood``, ``[..., C]``.

    Args:
        prior: ``[..., C]`` class probabilities (need not be normalised).
        likelihood: ``[..., C]`` ``P(observation | c)``, broadcast against ``prior``.

    Computed in log space with every factor floored at the smallest normal float: a likelihood
    that is zero for every class carries no information and returns the (normalised) prior; an
    all-zero prior is treated as uniform. The result is never NaN for finite, non-negative input.

    Example (hand-checked): prior (0.5, 0.3, 0.2), likelihood (0.2, 0.6, 0.2) → products
    (0.10, 0.18, 0.04), posterior (0.3125, 0.5625, 0.125).

    Raises:
        ValueError: mismatched class dims, or negative / NaN entries.
    """
    for name, t in (("prior", prior), ("likelihood", likelihood)):
        if t.ndim == 0:
            raise ValueError(f"{name} must have a class dim [..., C], got a scalar")
        if bool(torch.isnan(t).any()) or bool((t < 0).any()):
            raise ValueError(f"{name} must be non-negative and free of NaN")
    if prior.shape[-1] != likelihood.shape[-1]:
        raise ValueError(
            f"prior and likelihood need the same class dim, got {prior.shape[-1]} and {likelihood.shape[-1]}"
        )
    return bayes_update_log(torch.log(prior), torch.log(likelihood)).exp()


def expected_cost(probs: torch.Tensor, class_cost: torch.Tensor) -> torch.Tensor:
    """Expected cost ``Σ_c probs[..., c] · class_cost[c]``: ``[..., C]`` and ``[C]`` → ``[...]``."""
    if class_cost.ndim != 1:
        raise ValueError(f"class_cost must be [C], got shape {tuple(class_cost.shape)}")
    if probs.ndim == 0 or probs.shape[-1] != class_cost.shape[0]:
        raise ValueError(
            f"probs must be [..., C] with C = {class_cost.shape[0]} from class_cost, "
            f"got shape {tuple(probs.shape)}"
        )
    return (probs * class_cost.to(probs.dtype)).sum(-1)


def confusion_matrix(num_classes: int, accuracy: float, dtype: torch.dtype = torch.float32,
                     device=None) -> torch.Tensor:
    """``[C, C]`` confusion ``P(pred = j | true = i)``: ``accuracy`` on the diagonal, the rest spread evenly."""
    if num_classes < 2:
        raise ValueError(f"num_classes must be >= 2, got {num_classes}")
    if not 0.0 < accuracy <= 1.0:
        raise ValueError(f"accuracy must be in (0, 1], got {accuracy}")
    off = (1.0 - accuracy) / (num_classes - 1)
    m = torch.full((num_classes, num_classes), off, dtype=dtype, device=device)
    m.fill_diagonal_(accuracy)
    return m


class SimulatedSegmenter:
    """A segmenter that labels each point through a confusion matrix.

    ``confusion[i, j] = P(pred = j | true = i)`` (rows sum to 1). Calling it on true labels
    ``[...]`` returns the sampled predictions ``[...]`` (long) and each point's likelihood vector
    ``[..., C]``, ``likelihood[..., c] = P(pred | true = c) = confusion[c, pred]``.

    Example:
        >>> seg = SimulatedSegmenter.with_accuracy(0.7, num_classes=3)
        >>> pred, lik = seg(torch.tensor([0, 2, 1]), torch.Generator().manual_seed(0))
        >>> pred.shape, lik.shape
        (torch.Size([3]), torch.Size([3, 3]))
    """

    def __init__(self, confusion: torch.Tensor):
        if confusion.ndim != 2 or confusion.shape[0] != confusion.shape[1] or confusion.shape[0] < 2:
            raise ValueError(f"confusion must be a square [C, C] matrix, got shape {tuple(confusion.shape)}")
        if bool((confusion < 0).any()) or not torch.allclose(
            confusion.sum(1), torch.ones((), dtype=confusion.dtype, device=confusion.device), atol=1e-5
        ):
            raise ValueError("confusion rows must be non-negative and sum to 1")
        self.confusion = confusion
        self.num_classes = confusion.shape[0]
        self._cdf = confusion.cumsum(1)
        self._likelihood_table = confusion.t().contiguous()  # row pred: P(pred | c) over c
        self._log_confusion = torch.log(confusion.clamp(min=torch.finfo(confusion.dtype).tiny))
        self._log_likelihood_table = self._log_confusion.t().contiguous()
        self._accuracy: float | None = None

    @classmethod
    def with_accuracy(cls, accuracy: float, num_classes: int, dtype: torch.dtype = torch.float32,
                      device=None) -> "SimulatedSegmenter":
        """Correct with probability ``accuracy``, otherwise a uniformly drawn wrong class."""
        seg = cls(confusion_matrix(num_classes, accuracy, dtype, device))
        seg._accuracy = float(accuracy)
        return seg

    def predict(self, true_label: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Sampled predicted class per point, same shape as ``true_label`` (long)."""
        if true_label.dtype.is_floating_point or true_label.dtype == torch.bool:
            raise ValueError(f"true_label must be an integer tensor, got {true_label.dtype}")
        true_label = true_label.long()
        device = true_label.device
        if self._accuracy is not None:
            # Uniform off-diagonal confusion: two draws per point instead of a CDF search.
            u = torch.rand(true_label.shape, generator=generator, device=device)
            wrong = torch.floor(
                torch.rand(true_label.shape, generator=generator, device=device) * (self.num_classes - 1)
            ).long().clamp(max=self.num_classes - 2)
            shifted = torch.remainder(true_label + 1 + wrong, self.num_classes)
            return torch.where(u < self._accuracy, true_label, shifted)
        u = torch.rand(true_label.shape + (1,), generator=generator, dtype=self._cdf.dtype, device=device)
        pred = (u >= self._cdf[true_label]).sum(-1)
        return pred.clamp(max=self.num_classes - 1)

    def likelihood(self, predicted: torch.Tensor) -> torch.Tensor:
        """``P(pred | c)`` for every class ``c``, ``[..., C]``."""
        return self._likelihood_table[predicted]

    def log_likelihood(self, predicted: torch.Tensor) -> torch.Tensor:
        """``log P(pred | c)``, ``[..., C]`` (zeros floored at the smallest normal float)."""
        return self._log_likelihood_table[predicted]

    def log_likelihood_class_major(self, predicted: torch.Tensor) -> torch.Tensor:
        """``log P(pred | c)`` laid out class-major, ``[C, P]`` for flat ``predicted [P]``."""
        return self._log_confusion.index_select(1, predicted.reshape(-1))

    def __call__(self, true_label: torch.Tensor, generator: torch.Generator | None = None):
        pred = self.predict(true_label, generator)
        return pred, self.likelihood(pred)


class SemanticFusion:
    """Per-env class beliefs on a world-aligned grid that travels with the robot.

    World cell ``(a, b)`` covers ``[a·res, (a+1)·res) × [b·res, (b+1)·res)`` of the env's world.
    Each env stores ``grid_size × grid_size`` cells, world cell ``(a, b)`` in slot
    ``(a mod L, b mod L)``, tagged with ``(a, b)``: a direct-mapped cache of the world map. A slot
    whose tag differs from the cell asked for is unknown and reads as the prior, so as the robot
    walks, far cells are forgotten and new ones start from the prior, with no copying. This is
    exact as long as the cells one frame touches span fewer than ``grid_size`` cells per axis,
    which the constructor checks against the map window (radius ``window_radius``).

    Fused probabilities are floored at ``min_probability`` so that a cell can change its mind
    when an object is moved.

    Example:
        >>> fusion = SemanticFusion(num_envs=2, class_cost=torch.tensor([0.0, 1.0]))
        >>> pts = torch.zeros(2, 1, 2) + 0.01                # one point per env, world (m)
        >>> _ = fusion.update(pts, torch.tensor([0.2, 0.8]).expand(2, 1, 2))
        >>> fusion.probabilities(pts)                          # [2, 1, 2]
        tensor([[[0.2000, 0.8000]],
        <BLANKLINE>
                [[0.2000, 0.8000]]])
    """

    _EMPTY = torch.iinfo(torch.int64).min

    def __init__(
        self,
        num_envs: int,
        class_cost: torch.Tensor,
        *,
        grid_size: int = 48,
        resolution: float = MAP_RESOLUTION,
        prior: torch.Tensor | None = None,
        min_probability: float = 1e-4,
        window_radius: float = MAP_WINDOW_RADIUS,
        device=None,
        dtype: torch.dtype = torch.float32,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if class_cost.ndim != 1 or class_cost.shape[0] < 2:
            raise ValueError(f"class_cost must be [C] with C >= 2, got shape {tuple(class_cost.shape)}")
        needed = math.ceil(2 * window_radius / resolution) + 2
        if grid_size < needed:
            raise ValueError(
                f"grid_size {grid_size} is too small for a window of radius {window_radius} m at "
                f"{resolution} m: one frame spans up to {needed} cells"
            )
        if not 0.0 < min_probability < 1.0:
            raise ValueError(f"min_probability must be in (0, 1), got {min_probability}")
        c = class_cost.shape[0]
        if prior is None:
            prior = torch.full((c,), 1.0 / c, dtype=dtype, device=device)
        if prior.shape != (c,) or bool((prior < 0).any()) or not float(prior.sum()) > 0:
            raise ValueError(f"prior must be [C] = [{c}] non-negative with a positive sum")
        self.num_envs, self.num_classes, self.grid_size = num_envs, c, grid_size
        self.resolution = resolution
        self.class_cost = class_cost.to(dtype=dtype, device=device)
        self.log_prior = torch.log_softmax(
            torch.log(prior.to(dtype=dtype, device=device).clamp(min=torch.finfo(dtype).tiny)), -1
        )
        self.log_min_probability = math.log(min_probability)
        slots = num_envs * grid_size * grid_size
        # Class-major storage [C, N·L·L]: per-point gathers and scatters then move whole rows,
        # and the normalisation over classes runs across rows, which vectorises well.
        self.log_probs = self.log_prior[:, None].expand(c, slots).clone()
        self.tags = torch.full((slots,), self._EMPTY, dtype=torch.long, device=device)

    @property
    def device(self):
        return self.tags.device

    def _env_ids(self, env_ids, m):
        if env_ids is None:
            if m != self.num_envs:
                raise ValueError(f"got {m} envs of points but the fusion holds {self.num_envs}; pass env_ids")
            return torch.arange(self.num_envs, device=self.device)
        env_ids = torch.as_tensor(env_ids, device=self.device).long()
        if env_ids.shape != (m,):
            raise ValueError(f"env_ids must be [M] = [{m}], got shape {tuple(env_ids.shape)}")
        return env_ids

    def _slots(self, points: torch.Tensor, env_ids) -> tuple[torch.Tensor, torch.Tensor]:
        if points.ndim != 3 or points.shape[-1] != 2:
            raise ValueError(f"points must be [M, P, 2] world (x, y), got shape {tuple(points.shape)}")
        env_ids = self._env_ids(env_ids, points.shape[0])
        cell = torch.floor(points / self.resolution).long()
        a, b = cell[..., 0], cell[..., 1]
        size = self.grid_size
        slot = (env_ids[:, None] * size + torch.remainder(a, size)) * size + torch.remainder(b, size)
        return slot.reshape(-1), (a * 2**32 + b).reshape(-1)

    def reset(self, env_ids=None) -> None:
        """Forget everything for ``env_ids`` (long ``[M]`` or bool ``[N]``; default all)."""
        tags = self.tags.view(self.num_envs, -1)
        if env_ids is None:
            tags.fill_(self._EMPTY)
        else:
            tags[torch.as_tensor(env_ids, device=self.device)] = self._EMPTY

    def update(self, points: torch.Tensor, likelihood: torch.Tensor | None = None, env_ids=None, *,
               log_likelihood: torch.Tensor | None = None) -> torch.Tensor:
        """Fuse one frame of observed points; return the fused distribution at them.

        Args:
            points: ``[M, P, 2]`` world (x, y) of the points (m).
            likelihood: ``[M, P, C]`` ``P(S = observed | c)`` per point (or give ``log_likelihood``).
            env_ids: ``[M]`` long, the envs the rows belong to (default: all ``N``, in order).

        Returns:
            ``[M, P, C]`` posterior class probabilities of each point's cell, after the update.
        """
        if (likelihood is None) == (log_likelihood is None):
            raise ValueError("give exactly one of likelihood and log_likelihood")
        given = likelihood if log_likelihood is None else log_likelihood
        if given.shape != points.shape[:2] + (self.num_classes,):
            raise ValueError(
                f"likelihood must be [M, P, C] = {list(points.shape[:2]) + [self.num_classes]}, "
                f"got {list(given.shape)}"
            )
        given = given.reshape(-1, self.num_classes).t().to(self.log_probs.dtype)
        floor = _log_floor(self.log_probs.dtype)
        log_lik = torch.log(given.clamp(min=math.exp(floor))) if log_likelihood is None else given.clamp(min=floor)
        probs = self.update_class_major(points, log_lik, env_ids)
        return probs.t().view(points.shape[:2] + (self.num_classes,))

    def update_class_major(self, points: torch.Tensor, log_likelihood: torch.Tensor, env_ids=None) -> torch.Tensor:
        """:meth:`update` with class-major, finite log-likelihoods ``[C, M·P]``; returns ``[C, M·P]``.

        The layout the fusion works in, for callers that build their likelihoods that way
        (no transposes): rows are classes, columns the points in ``points [M, P, 2]`` order.
        """
        slot, key = self._slots(points, env_ids)
        if log_likelihood.shape != (self.num_classes, slot.numel()):
            raise ValueError(
                f"log_likelihood must be [C, M·P] = [{self.num_classes}, {slot.numel()}], "
                f"got {list(log_likelihood.shape)}"
            )
        stale = slot[self.tags[slot] != key]
        if stale.numel() > 0:  # cells seen for the first time (or again after being evicted)
            self.log_probs.index_copy_(1, stale, self.log_prior[:, None].expand(-1, stale.numel()))
        self.tags[slot] = key
        # Points sharing a cell multiply their likelihoods: their logs add up.
        self.log_probs.index_add_(1, slot, log_likelihood)
        posterior = torch.log_softmax(self.log_probs.index_select(1, slot), dim=0)
        self.log_probs.index_copy_(1, slot, posterior.clamp_(min=self.log_min_probability))
        return torch.softmax(posterior, dim=0)

    def probabilities(self, points: torch.Tensor, env_ids=None) -> torch.Tensor:
        """Fused class distribution at world ``points [M, P, 2]`` → ``[M, P, C]`` (prior where unknown)."""
        return self._class_major_probabilities(points, env_ids).t().reshape(points.shape[:2] + (self.num_classes,))

    def _class_major_probabilities(self, points, env_ids) -> torch.Tensor:
        slot, key = self._slots(points, env_ids)
        known = self.tags[slot] == key
        logits = torch.where(known, self.log_probs.index_select(1, slot), self.log_prior[:, None])
        return torch.softmax(logits, dim=0)  # [C, M·P]

    def cost(self, points: torch.Tensor, env_ids=None) -> torch.Tensor:
        """Expected semantic cost at world ``points [M, P, 2]`` → ``[M, P]``."""
        probs = self._class_major_probabilities(points, env_ids)
        return (self.class_cost @ probs).view(points.shape[:2])

    def cost_map(self, base_pose: torch.Tensor, env_ids=None, grid: MapGrid = DEFAULT_GRID) -> torch.Tensor:
        """Heading-frame cost map ``[M, X, Y]`` read at ``base_pose [M, 3]`` (cell centres)."""
        if base_pose.ndim != 2 or base_pose.shape[-1] != 3:
            raise ValueError(f"base_pose must be [M, 3], got shape {tuple(base_pose.shape)}")
        centres = grid.cell_centres(base_pose.dtype, base_pose.device).reshape(1, -1, 2)
        points = heading_to_world(centres.expand(base_pose.shape[0], -1, -1), base_pose)
        return self.cost(points, env_ids).view((base_pose.shape[0],) + grid.shape)
