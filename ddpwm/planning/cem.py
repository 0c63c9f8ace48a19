"""Trajectory optimisers behind one interface: the Cross-Entropy Method (Algorithm 1) and a gradient planner.

Both optimise a batch of B independent problems (one per episode) in the world model's normalised action
space. ``rollout_cost(actions (B, S, H, Da)) -> cost (B, S)`` evaluates S candidate sequences of every problem
in one call, so B episodes x S samples go through one batched ``WorldModel.rollout``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch

log = logging.getLogger(__name__)

RolloutCost = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class PlanResult:
    """What a planner returns for a batch of B problems."""

    actions: torch.Tensor  # (B, H, Da) the final mean (CEM) / best sequence (gradient), normalised space
    cost: torch.Tensor  # (B,) cost of the returned plan's distribution: mean elite cost (CEM) / best cost
    cost_history: list[torch.Tensor] = field(default_factory=list)  # per iteration, (B,) mean elite cost
    nonfinite: int = 0  # how many sampled costs were NaN/inf (reported, never used as elites)


def _generators(
    generator: torch.Generator | Sequence[torch.Generator] | None, default: torch.Generator, batch: int
) -> list[torch.Generator] | torch.Generator:
    if generator is None:
        return default
    if isinstance(generator, torch.Generator):
        return generator
    gens = list(generator)
    if len(gens) != batch:
        raise ValueError(f"planner: got {len(gens)} generators for a batch of {batch} problems")
    return gens


def _randn(shape: tuple[int, ...], gens: list[torch.Generator] | torch.Generator, device, dtype) -> torch.Tensor:
    """Standard normal (B, ...): from one generator, or row b from generator b (then a problem's samples do
    not depend on which other problems share the batch). Drawn on the generators' device, then moved."""
    if isinstance(gens, torch.Generator):
        return torch.randn(shape, generator=gens, device=gens.device, dtype=dtype).to(device)
    return torch.stack([torch.randn(shape[1:], generator=g, device=g.device, dtype=dtype) for g in gens]).to(device)


def colored_noise_filter(steps: int, beta: float) -> torch.Tensor:
    """The (2 * steps, steps) matrix that turns 2 * steps white draws into ``steps`` of power-law noise.

    Noise whose power spectrum falls as 1 / f^beta (iCEM, Pinneri et al. 2020: beta 0 is white, 2 is Brownian-like):
    white noise over twice the horizon is shaped in the Fourier domain and its first half kept, so the end of a
    sequence is not tied to its start as the periodic FFT construction would tie it. Columns are scaled so every
    step has unit variance. Written here rather than taken from a package: the draws must come from the planner's
    per-problem torch generators, and the filter is one (2T, T) matrix computed once.
    """
    if steps < 1 or beta < 0:
        raise ValueError(f"colored noise: need steps >= 1 and beta >= 0, got steps={steps}, beta={beta}")
    n = 2 * steps
    freq = torch.fft.rfftfreq(n, dtype=torch.float64)  # (n // 2 + 1,)
    freq[0] = freq[1]  # the constant component gets the lowest frequency's weight (finite, the largest)
    scale = freq.pow(-beta / 2)
    impulse = torch.eye(n, dtype=torch.float64)  # (n, n): row j is the unit draw at time j
    shaped = torch.fft.irfft(torch.fft.rfft(impulse, dim=-1) * scale, n=n, dim=-1)  # (n, n): draw j -> all times
    filt = shaped[:, :steps]  # (2T, T)
    return (filt / filt.pow(2).sum(dim=0, keepdim=True).sqrt()).float()


def _check_costs(cost: torch.Tensor, batch: int, samples: int) -> torch.Tensor:
    if not isinstance(cost, torch.Tensor) or cost.shape != (batch, samples):
        shape = tuple(cost.shape) if isinstance(cost, torch.Tensor) else type(cost).__name__
        raise ValueError(f"rollout_cost must return a ({batch}, {samples}) tensor, got {shape}")
    return cost


class CEMPlanner:
    """Cross-Entropy Method over action sequences (paper Algorithm 1, DINO-WM's settings as defaults).

    A diagonal Gaussian N(mu, sigma^2) over the (H, Da) sequence, mu0 = 0, sigma0 = ``init_std``. Each of the
    ``iterations`` draws ``num_samples`` sequences (sample 0 is mu itself), keeps the ``num_elites`` cheapest and
    sets mu, sigma to the elites' mean and standard deviation. The output is the final mu.

    ``keep_elites`` (iCEM, Pinneri et al. 2020: 0 = off, as DINO-WM): the cheapest ``keep_elites`` sequences of an
    iteration replace the last samples of the next one, so a good sequence found early is not lost when the
    distribution moves; the other samples are drawn exactly as without it.

    ``noise_beta`` (iCEM's colored noise: 0 = white, as DINO-WM): draws are correlated in time with a 1 / f^beta
    spectrum over the ``H * noise_substeps`` env steps of a sequence, where a model step's Da values are
    ``noise_substeps`` env actions one after the other (the frameskip); each value keeps unit variance before
    sigma scales it. With frameskip 5, white noise makes the agent zig-zag within every model step, which a
    data policy of straight pushes never shows the world model.

    ``return_best`` (False = the final mu, as DINO-WM): return the cheapest sequence scored in any iteration
    instead, and its cost. The mean of the elites is not itself an elite: where the cost is sharp (contacts), it
    can cost more than each of them, and a re-planning MPC that warm-starts from it loses ground each decision.

    ``prior_fraction`` (0 = off, as DINO-WM) and ``plan(prior=...)``: sequences of the data's own actions
    (``ddpwm.planning.prior``, normalised), one library for every problem (L, H, Da) or one per problem
    (B, L, H, Da). In each of the first ``prior_iterations`` iterations (None: all), ``prior_samples`` =
    ``round(prior_fraction * num_samples)`` of the samples after sample 0 are drawn uniformly from the library
    instead of from N(mu, sigma^2); they compete for the elites like any other sample.

    A non-finite cost is logged with its problem and sample index and never becomes an elite; if every sample
    of a problem is non-finite the planner raises.
    """

    def __init__(
        self,
        horizon: int = 5,
        num_samples: int = 300,
        num_elites: int = 30,
        iterations: int = 30,
        init_std: float = 1.0,
        seed: int = 0,
        generator: torch.Generator | None = None,
        keep_elites: int = 0,
        return_best: bool = False,
        noise_beta: float = 0.0,
        noise_substeps: int = 1,
        prior_fraction: float = 0.0,
        prior_iterations: int | None = None,
    ) -> None:
        if not 1 <= num_elites <= num_samples:
            raise ValueError(f"CEMPlanner: need 1 <= num_elites <= num_samples, got {num_elites}, {num_samples}")
        if not 0 <= keep_elites <= min(num_elites, num_samples - 1):
            raise ValueError(f"CEMPlanner: keep_elites must be in 0..min(num_elites, num_samples - 1) = "
                             f"0..{min(num_elites, num_samples - 1)}, got {keep_elites}")
        if horizon < 1 or iterations < 1 or init_std <= 0:
            raise ValueError(
                f"CEMPlanner: horizon, iterations must be >= 1 and init_std > 0, got {horizon}, {iterations}, {init_std}"
            )
        if noise_beta < 0 or noise_substeps < 1:
            raise ValueError(f"CEMPlanner: need noise_beta >= 0 and noise_substeps >= 1, got {noise_beta}, "
                             f"{noise_substeps}")
        self.horizon = horizon
        self.num_samples = num_samples
        self.num_elites = num_elites
        self.iterations = iterations
        self.init_std = init_std
        self.keep_elites = keep_elites
        self.return_best = bool(return_best)
        self.noise_beta = float(noise_beta)
        self.noise_substeps = int(noise_substeps)
        if not 0.0 <= prior_fraction <= 1.0:
            raise ValueError(f"CEMPlanner: prior_fraction must be in [0, 1], got {prior_fraction}")
        if prior_iterations is not None and prior_iterations < 1:
            raise ValueError(f"CEMPlanner: prior_iterations must be >= 1 or None (all), got {prior_iterations}")
        self.prior_fraction = float(prior_fraction)
        self.prior_iterations = None if prior_iterations is None else int(prior_iterations)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(seed)

    @property
    def prior_samples(self) -> int:
        """Samples per iteration drawn from the prior: they fill slots 1.. of the S, before any kept elites."""
        return min(round(self.prior_fraction * self.num_samples), self.num_samples - 1 - self.keep_elites)

    def _noise(self, B: int, H: int, Da: int, gens, device, dtype) -> Callable[[], torch.Tensor]:
        """A function drawing one iteration's standard-normal (B, S, H, Da) sample noise, white or colored."""
        S = self.num_samples
        if self.noise_beta == 0:
            return lambda: _randn((B, S, H, Da), gens, device, dtype)
        k = self.noise_substeps
        if Da % k:
            raise ValueError(f"CEMPlanner: action_dim {Da} is not noise_substeps={k} env actions of equal size")
        T, A = H * k, Da // k
        filt = colored_noise_filter(T, self.noise_beta).to(device, dtype)  # (2T, T)

        def draw() -> torch.Tensor:
            white = _randn((B, S, A, 2 * T), gens, device, dtype)  # (B, S, A, 2T)
            colored = white @ filt  # (B, S, A, T)
            return colored.transpose(-1, -2).reshape(B, S, H, Da)  # (B, S, T, A) -> (B, S, H, k * A)

        return draw

    @staticmethod
    def _prior_draw(prior: torch.Tensor, n: int, B: int, gens) -> torch.Tensor:
        """``n`` library sequences per problem, uniformly with replacement: (B, n, H, Da), row b from generator b.
        ``prior``: (L, H, Da) shared or (B, L, H, Da) per problem."""
        L = prior.shape[-3]
        if isinstance(gens, torch.Generator):
            idx = torch.randint(L, (B, n), generator=gens, device=gens.device).cpu()
        else:
            idx = torch.stack([torch.randint(L, (n,), generator=g, device=g.device).cpu() for g in gens])
        if prior.ndim == 3:
            return prior[idx]
        return prior[torch.arange(B)[:, None], idx]

    @torch.no_grad()
    def plan(
        self,
        rollout_cost: RolloutCost,
        batch: int,
        action_dim: int,
        init_mean: torch.Tensor | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        device: torch.device | str = "cpu",
        prior: torch.Tensor | None = None,
    ) -> PlanResult:
        """Optimise ``batch`` problems; ``init_mean`` (B, H, Da) warm-starts mu (default zeros).

        ``generator``: one for the batch, or one per problem (default: the planner's own). ``prior``: the action
        sequences ``prior_fraction`` of the samples come from, (L, H, Da) or (B, L, H, Da); required when
        ``prior_fraction`` > 0, refused when it is 0.
        """
        B, S, H, E = batch, self.num_samples, self.horizon, self.num_elites
        gens = _generators(generator, self.generator, B)
        mu = torch.zeros(B, H, action_dim, device=device) if init_mean is None else init_mean.to(device).clone()
        if mu.shape != (B, H, action_dim):
            raise ValueError(f"CEMPlanner: init_mean must be ({B}, {H}, {action_dim}), got {tuple(mu.shape)}")
        sigma = torch.full_like(mu, self.init_std)  # (B, H, Da)
        history, nonfinite, elite_cost, kept = [], 0, None, None
        best_cost = torch.full((B,), float("inf"), device=device)  # (B,) the cheapest sequence scored so far
        best = mu.clone()  # (B, H, Da)
        K = self.keep_elites
        draw = self._noise(B, H, action_dim, gens, device, mu.dtype)
        P = self.prior_samples
        if (prior is None) != (P == 0):
            raise ValueError(f"CEMPlanner: prior_fraction={self.prior_fraction} draws {P} samples per iteration from "
                             f"the data's sequences; plan(prior=...) was {'not ' if prior is None else ''}given")
        if prior is not None:
            shared_ok = prior.ndim == 3 and tuple(prior.shape[1:]) == (H, action_dim)
            per_problem_ok = prior.ndim == 4 and tuple(prior.shape[:1] + prior.shape[2:]) == (B, H, action_dim)
            if not (shared_ok or per_problem_ok) or prior.shape[-3] == 0:
                raise ValueError(f"CEMPlanner: the prior must be (L, {H}, {action_dim}) or ({B}, L, {H}, "
                                 f"{action_dim}) sequences, got {tuple(prior.shape)}")
            prior = prior.float()
        prior_its = self.iterations if self.prior_iterations is None else self.prior_iterations
        for it in range(self.iterations):
            eps = draw()  # (B, S, H, Da)
            samples = mu[:, None] + sigma[:, None] * eps
            samples[:, 0] = mu
            if P and it < prior_its:
                samples[:, 1 : 1 + P] = self._prior_draw(prior, P, B, gens).to(device, samples.dtype)  # (B, P, H, Da)
            if kept is not None:  # the previous iteration's best, re-scored beside the new draws
                samples[:, S - K :] = kept
            cost = _check_costs(rollout_cost(samples), B, S).float()  # (B, S)
            finite = torch.isfinite(cost)
            if not finite.all():
                nonfinite += int((~finite).sum())
                for b in torch.nonzero(~finite.all(dim=1)).flatten().tolist():
                    bad = torch.nonzero(~finite[b]).flatten().tolist()
                    if not finite[b].any():
                        raise FloatingPointError(
                            f"CEM iteration {it}: every one of the {S} sampled costs of problem {b} is NaN/inf "
                            f"(the world model's rollout or the goal embedding is not finite)"
                        )
                    log.warning("CEM iteration %d, problem %d: non-finite cost for samples %s (excluded)", it, b, bad)
            ranked = torch.where(finite, cost, torch.full_like(cost, float("inf")))
            elite_val, elite_idx = ranked.topk(E, dim=1, largest=False)  # (B, E)
            valid = torch.isfinite(elite_val)  # (B, E): fewer than E finite samples -> fewer elites
            elites = samples.gather(1, elite_idx[..., None, None].expand(-1, -1, H, action_dim))  # (B, E, H, Da)
            better = elite_val[:, 0] < best_cost  # (B,) topk is sorted: elite 0 is the iteration's cheapest
            best_cost = torch.where(better, elite_val[:, 0], best_cost)
            best = torch.where(better[:, None, None], elites[:, 0], best)
            w = valid.float()[..., None, None]  # (B, E, 1, 1)
            n = w.sum(dim=1)  # (B, 1, 1)
            mu = (elites * w).sum(dim=1) / n
            var = ((elites - mu[:, None]).pow(2) * w).sum(dim=1) / (n - 1).clamp(min=1)  # unbiased, as torch.std
            sigma = var.sqrt()
            elite_cost = (torch.where(valid, elite_val, 0.0)).sum(dim=1) / valid.sum(dim=1)  # (B,)
            history.append(elite_cost.cpu())
            # topk is sorted: the K cheapest; carried only when they are all finite
            kept = elites[:, :K].clone() if K and valid[:, :K].all() else None
        if self.return_best:
            return PlanResult(actions=best, cost=best_cost, cost_history=history, nonfinite=nonfinite)
        return PlanResult(actions=mu, cost=elite_cost, cost_history=history, nonfinite=nonfinite)


class GradientPlanner:
    """Gradient descent on the action sequences through the differentiable world model (DINO-WM's GD planner).

    ``num_samples`` sequences per problem start from N(0, init_std^2) and are optimised by Adam for
    ``iterations`` steps on the summed cost; the cheapest sequence at the end is returned. Same interface as
    ``CEMPlanner``; ``rollout_cost`` must be differentiable with respect to the actions.
    """

    def __init__(
        self,
        horizon: int = 5,
        num_samples: int = 16,
        iterations: int = 100,
        lr: float = 0.1,
        init_std: float = 1.0,
        seed: int = 0,
        generator: torch.Generator | None = None,
    ) -> None:
        if horizon < 1 or iterations < 1 or num_samples < 1 or lr <= 0:
            raise ValueError(
                f"GradientPlanner: horizon, iterations, num_samples >= 1 and lr > 0 required, "
                f"got {horizon}, {iterations}, {num_samples}, {lr}"
            )
        self.horizon = horizon
        self.num_samples = num_samples
        self.iterations = iterations
        self.lr = lr
        self.init_std = init_std
        self.generator = generator if generator is not None else torch.Generator().manual_seed(seed)

    def plan(
        self,
        rollout_cost: RolloutCost,
        batch: int,
        action_dim: int,
        init_mean: torch.Tensor | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        device: torch.device | str = "cpu",
    ) -> PlanResult:
        """Optimise ``batch`` problems; ``init_mean`` (B, H, Da) is added to the initial samples."""
        B, S, H = batch, self.num_samples, self.horizon
        gens = _generators(generator, self.generator, B)
        x = self.init_std * _randn((B, S, H, action_dim), gens, device, torch.float32)  # (B, S, H, Da)
        x[:, 0] = 0.0
        if init_mean is not None:
            x = x + init_mean.to(device)[:, None]
        x.requires_grad_(True)
        opt = torch.optim.Adam([x], lr=self.lr)
        history = []
        with torch.enable_grad():
            for it in range(self.iterations):
                cost = _check_costs(rollout_cost(x), B, S)
                if not torch.isfinite(cost).all():
                    bad = torch.nonzero(~torch.isfinite(cost)).tolist()
                    raise FloatingPointError(f"gradient planner iteration {it}: non-finite cost at (problem, sample) {bad}")
                opt.zero_grad(set_to_none=True)
                # gradients for the actions only: a model in training keeps its parameters' .grad untouched
                (x.grad,) = torch.autograd.grad(cost.sum(), [x])
                opt.step()
                history.append(cost.detach().min(dim=1).values.cpu())
        with torch.no_grad():
            cost = _check_costs(rollout_cost(x), B, S)
            cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, float("inf")))
            best_cost, best = cost.min(dim=1)  # (B,)
            actions = x.detach()[torch.arange(B), best]  # (B, H, Da)
        return PlanResult(actions=actions, cost=best_cost, cost_history=history)
