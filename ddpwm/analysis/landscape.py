"""Cost landscape of an observation model on a task: does MSE in its patch tokens tell a planner how far it is?

    python -m ddpwm.analysis.landscape env=wall encoder=ssl ckpt=outputs/wall/encoder/encoder.pt
    python -m ddpwm.analysis.landscape env=pointmaze encoder=random baselines=[pixels]

For each encoder (the selected ``encoder`` plus the ``baselines``: ``pixels``, the random DINOv2 stand-in
``random`` and ``dinov2`` when its weights are present) it measures, on states placed with ``set_state``:

* ``spearman``: over random (state, goal) pairs drawn from the task's own start/goal sampler, the Spearman rank
  correlation between the planning cost MSE(z(state), z(goal)) and the true distance of the states' position
  dimensions (``scipy.stats.spearmanr``) -- or, for the deformable tasks, the task's own metric (``distance:
  chamfer`` in ddpwm/conf/landscape.yaml: ``env.eval_state``'s Chamfer distance of the particle sets).
* ``spearman_parts``: the same against the distance of each named part of the state alone (``parts`` of a task
  in ddpwm/conf/landscape.yaml; Push-T: the agent's and the T's position), to see which object the cost orders;
  ``distance.parts_spearman`` is each part's own distance against the total, the Spearman of a cost that
  orders that part alone.
* ``flat_share``: among the pairs farther apart than ``far``, the share whose cost does not fall -- by more
  than ``eps`` relative -- when the state moves ``probe_step`` straight towards the goal: there the planner
  gets no signal (pixels, for instance, once the agent no longer overlaps its goal).
* ``planning`` (with ``alpha=A stats_data=DIR``): the same Spearman and flat share for the cost the planner with the
  true dynamics (``analysis.oracle_plan``) minimises, MSE(z) + A x MSE(proprio) with the proprio z-scored by the
  training split of DIR (``alpha=task``: the task's ``env.planner.alpha``). On Push-T the proprio (the agent's
  position) competes with the visual term for the order: which object the planning cost orders shows in its
  ``spearman_parts``.
* ``change_share`` (the paper's Fig. 1b premise): over data-policy transitions of one model step (frameskip
  env steps), the share of the token-change energy sum_i ||z'_i - z_i||^2 that falls in the patches whose
  pixels changed, next to ``changed_patch_frac``, the share of patches that changed at all (what the energy
  share would be if the change were spread evenly).

Writes ``output`` (JSON, atomically) and prints a table.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from scipy.stats import spearmanr
from torch import nn

from ddpwm.conf import config_dir
from ddpwm.models.encoders import build_encoder
from ddpwm.models.encoders.ssl import changed_patches
from ddpwm.utils.io import write_text_atomic
from ddpwm.utils.results import append_record

DEFAULT_ENCODER = "ssl"  # the encoder group option of ddpwm/conf/landscape.yaml's defaults


# ---- the measurements (plain functions: the tests call them on hand-made cases) ------------------------------
def pair_costs(z_state: torch.Tensor, z_goal: torch.Tensor) -> np.ndarray:
    """Planning cost of each pair: MSE over all patch tokens, (P, N, D) x 2 -> (P,)."""
    return (z_state.float() - z_goal.float()).pow(2).mean(dim=(1, 2)).cpu().numpy()


def rank_correlation(cost: np.ndarray, distance: np.ndarray) -> float:
    """Spearman correlation of cost and distance (NaN when either is constant)."""
    if np.ptp(cost) == 0 or np.ptp(distance) == 0:
        return float("nan")
    return float(spearmanr(cost, distance).statistic)


def flat_share(cost: np.ndarray, cost_closer: np.ndarray, distance: np.ndarray, far: float, eps: float) -> float:
    """Share of far pairs (distance > ``far``) whose cost drops by less than ``eps`` (relative) when the state
    moves towards the goal; NaN without far pairs."""
    far_mask = distance > far
    if not far_mask.any():
        return float("nan")
    drop = (cost[far_mask] - cost_closer[far_mask]) / np.maximum(cost[far_mask], 1e-12)
    return float((drop < eps).mean())


def change_energy_share(z_prev: torch.Tensor, z_next: torch.Tensor, moved: torch.Tensor) -> tuple[float, float]:
    """(energy share in the moved patches, share of patches that moved), averaged over transitions.

    z_prev, z_next: (M, N, D) tokens; moved: (M, N) bool. Transitions without any token change are skipped."""
    energy = (z_next.float() - z_prev.float()).pow(2).sum(-1)  # (M, N)
    total = energy.sum(1)  # (M,)
    keep = total > 0
    share = ((energy * moved).sum(1)[keep] / total[keep]).mean().item() if keep.any() else float("nan")
    return share, moved.float().mean().item()


# ---- sampling states from the task ----------------------------------------------------------------------------
class TaskProbe:
    """Places a task's env in given states and renders them; draws the pairs and transitions measured."""

    def __init__(self, env_cfg: Any, image_size: int, seed: int) -> None:
        from ddpwm.envs import env_id

        kwargs = dict(OmegaConf.to_container(env_cfg.kwargs, resolve=True)) if env_cfg.get("kwargs") else {}
        kwargs["image_size"] = image_size
        self.gym_env = gym.make(env_id(env_cfg.id), render_mode="rgb_array", **kwargs)
        self.gym_env.reset(seed=seed)
        self.env = self.gym_env.unwrapped
        self.frameskip = int(env_cfg.frameskip)

    def render_states(self, states: np.ndarray) -> torch.Tensor:
        """(M, state_dim) -> (M, 3, S, S) uint8 frames."""
        frames = []
        for s in states:
            self.env.set_state(s)
            frames.append(np.asarray(self.env.render()))
        return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()

    def proprio_of(self, states: np.ndarray) -> np.ndarray:
        """(M, state_dim) -> (M, P) raw proprio of each state placed with ``set_state``."""
        out = []
        for s in states:
            self.env.set_state(s)
            out.append(np.asarray(self.env.proprio(), np.float64))
        return np.stack(out)

    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` states from the task's evaluation sampler (starts and goals pooled)."""
        states: list[np.ndarray] = []
        while len(states) < n:
            start, goal = self.env.sample_start_goal(rng)
            states += [np.asarray(start, np.float64), np.asarray(goal, np.float64)]
        return np.stack(states[:n])

    def transitions(self, rng: np.random.Generator, starts: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """One model step (``frameskip`` env steps of the data policy) from each start: two (M, 3, S, S) batches."""
        before, after = [], []
        for s in starts:
            self.env.set_state(s)
            obs = self.env.observation()
            before.append(obs["visual"])
            policy = self.env.data_policy(rng)
            for _ in range(self.frameskip):
                obs, *_ = self.env.step(policy(obs))
            after.append(obs["visual"])
        to_t = lambda xs: torch.from_numpy(np.stack(xs)).permute(0, 3, 1, 2).contiguous()  # noqa: E731
        return to_t(before), to_t(after)


@torch.no_grad()
def encode(encoder: nn.Module, frames: torch.Tensor, batch_size: int) -> torch.Tensor:
    """(M, 3, S, S) uint8 -> (M, N, D) tokens, in chunks."""
    return torch.cat([encoder(frames[i : i + batch_size]).float() for i in range(0, len(frames), batch_size)])


def measure(
    encoder: nn.Module, frames: dict[str, torch.Tensor], pairs: dict[str, np.ndarray], cfg: Any
) -> dict[str, Any]:
    """All metrics of one encoder on the rendered probe set (see the module docstring)."""
    t0 = time.perf_counter()
    bs = int(cfg.batch_size)
    z_pool = encode(encoder, frames["pool"], bs)  # (M, N, D)
    z_goal = z_pool[pairs["goal"]]  # (P, N, D)
    cost = pair_costs(z_pool[pairs["state"]], z_goal)
    z_closer = encode(encoder, frames["closer"], bs)  # (Q, N, D), Q probes = the first Q pairs
    q = len(z_closer)
    cost_closer = pair_costs(z_closer, z_goal[:q])
    moved = changed_patches(frames["before"], frames["after"], encoder.image_size, encoder.patch_size,
                            float(cfg.change_threshold))
    share, moved_frac = change_energy_share(
        encode(encoder, frames["before"], bs), encode(encoder, frames["after"], bs), moved
    )
    dist = pairs["distance"]
    planning = None
    if pairs.get("proprio") is not None:  # the oracle planner's cost: + alpha x MSE of the z-scored proprio
        alpha, pro, pro_closer = pairs["alpha"], pairs["proprio"], pairs["proprio_closer"]
        plan_cost = cost + alpha * ((pro[pairs["state"]] - pro[pairs["goal"]]) ** 2).mean(1)
        plan_closer = cost_closer + alpha * ((pro_closer - pro[pairs["goal"][:q]]) ** 2).mean(1)
        planning = {
            "alpha": alpha,
            "spearman": rank_correlation(plan_cost, dist),
            "spearman_parts": {k: rank_correlation(plan_cost, d) for k, d in pairs.get("parts", {}).items()},
            "flat_share": flat_share(plan_cost[:q], plan_closer, dist[:q], float(cfg.task.far), float(cfg.eps)),
        }
    return {
        "encoder": encoder.name,
        "cache_key": encoder.cache_key(),
        "num_patches": int(encoder.num_patches),
        "spearman": rank_correlation(cost, dist),
        # against each part's distance alone: which object the cost orders (the parts are independent draws)
        "spearman_parts": {k: rank_correlation(cost, d) for k, d in pairs.get("parts", {}).items()},
        "flat_share": flat_share(cost[:q], cost_closer, dist[:q], float(cfg.task.far), float(cfg.eps)),
        "change_share": share,
        "changed_patch_frac": moved_frac,
        # the first pool state rendered a second time: placing the same state again must cost exactly 0
        "cost_identical": float(pair_costs(encode(encoder, frames["again"], bs), z_pool[:1])[0]),
        "cost_median": float(np.median(cost)),
        **({"planning": planning} if planning is not None else {}),
        "seconds": round(time.perf_counter() - t0, 2),
    }


def probe_set(cfg: Any) -> tuple[dict[str, torch.Tensor], dict[str, np.ndarray]]:
    """Render the pool of states, the pairs' 'one step closer' states and the transitions of the task."""
    rng = np.random.default_rng(int(cfg.seed))
    probe = TaskProbe(cfg.env, int(cfg.image_size), int(cfg.seed))
    pool = probe.sample_states(rng, int(cfg.num_states))
    state = rng.integers(0, len(pool), int(cfg.num_pairs))
    goal = (state + rng.integers(1, len(pool), len(state))) % len(pool)  # never the state itself
    q = min(int(cfg.num_probes), len(state))
    metric = cfg.task.get("distance")
    if metric:  # a metric of env.eval_state over whole states (Rope, Granular: Chamfer of the particle sets)
        distance = np.array([float(probe.env.eval_state(pool[g], pool[s])[metric]) for s, g in zip(state, goal)])
        # one step closer = the particles moved the fraction probe_step of the way to the goal's (index-matched;
        # the particles of these tasks keep their order, so this is a morph of the shape, rendered as any state)
        closer = pool[state[:q]] + float(cfg.task.probe_step) * (pool[goal[:q]] - pool[state[:q]])
    else:  # Euclidean distance of the position dims; one step closer = probe_step state units straight to the goal
        dims = list(cfg.task.position_dims)
        delta = pool[goal][:, dims] - pool[state][:, dims]  # (P, d)
        distance = np.linalg.norm(delta, axis=1)
        closer = pool[state[:q]].copy()
        unit = delta[:q] / np.maximum(distance[:q, None], 1e-12)
        closer[:, dims] += float(cfg.task.probe_step) * unit
    # the distance of each named part of the state alone (Push-T: the agent's, the T's), for spearman_parts
    parts = {name: np.linalg.norm(pool[goal][:, list(d)] - pool[state][:, list(d)], axis=1)
             for name, d in (cfg.task.get("parts") or {}).items()}
    starts = pool[rng.choice(len(pool), int(cfg.num_transitions), replace=len(pool) < int(cfg.num_transitions))]
    before, after = probe.transitions(rng, starts)
    frames = {"pool": probe.render_states(pool), "closer": probe.render_states(closer), "before": before,
              "after": after, "again": probe.render_states(pool[:1])}
    out = {"state": state, "goal": goal, "distance": distance, "parts": parts}
    alpha = cfg.get("alpha")
    if alpha is not None:  # the planning cost's proprio term, z-scored as the planner does
        if not cfg.get("stats_data"):
            raise ValueError("landscape: alpha=... needs stats_data=DIR, the training dataset whose split's "
                             "statistics z-score the proprio as the planner does")
        from ddpwm.data.split import dataset_stats
        from ddpwm.planning.normalize import Normalizer

        norm = Normalizer.from_stats(dataset_stats(str(cfg.stats_data)))
        out["alpha"] = float(cfg.env.planner.alpha) if alpha == "task" else float(alpha)
        out["proprio"] = norm.proprio(probe.proprio_of(pool)).astype(np.float64)
        out["proprio_closer"] = norm.proprio(probe.proprio_of(closer)).astype(np.float64)
    probe.gym_env.close()
    return frames, out


def run(cfg: DictConfig, encoder_cfgs: dict[str, Any]) -> dict[str, Any]:
    """Measure every encoder of ``encoder_cfgs`` (name -> encoder config) on the task of ``cfg``."""
    torch.manual_seed(int(cfg.seed))
    frames, pairs = probe_set(cfg)
    rows: dict[str, Any] = {}
    for label, enc_cfg in encoder_cfgs.items():
        try:
            encoder = build_encoder(enc_cfg)
        except (FileNotFoundError, OSError) as err:
            if label == "dinov2":  # the real DINOv2 only "when its weights are present"
                rows[label] = {"absent": str(err).splitlines()[0]}
                continue
            raise
        rows[label] = measure(encoder.eval(), frames, pairs, cfg)
    return {
        "env": cfg.env.name,
        "settings": {k: OmegaConf.to_container(cfg, resolve=True)[k] for k in
                     ("seed", "image_size", "num_states", "num_pairs", "num_probes", "num_transitions", "eps",
                      "change_threshold", "task")},
        "distance": {"min": float(pairs["distance"].min()), "median": float(np.median(pairs["distance"])),
                     "max": float(pairs["distance"].max()),
                     # each part's distance alone against the total: what a cost that ordered only that part
                     # (perfectly) would score, the bound of an encoder that sees one object
                     "parts_spearman": {k: rank_correlation(d, pairs["distance"])
                                        for k, d in pairs.get("parts", {}).items()}},
        "encoders": rows,
    }


def format_table(result: dict[str, Any]) -> str:
    head = f"{'encoder':<28}{'spearman':>9}{'flat':>7}{'chg_share':>10}{'chg_frac':>9}{'cost(s,s)':>10}{'sec':>7}"
    lines = [f"cost landscape on {result['env']}", head, "-" * len(head)]
    for label, r in result["encoders"].items():
        if "absent" in r:
            lines.append(f"{label:<28}  weights absent: {r['absent'][:80]}")
            continue
        lines.append(f"{label + ' ' + r['encoder'][:27 - len(label)]:<28}{r['spearman']:>9.3f}{r['flat_share']:>7.2f}"
                     f"{r['change_share']:>10.3f}{r['changed_patch_frac']:>9.3f}{r['cost_identical']:>10.2g}"
                     f"{r['seconds']:>7.1f}")
        if r.get("spearman_parts"):
            lines.append(" " * 4 + "spearman against each part: "
                         + ", ".join(f"{k} {v:.3f}" for k, v in r["spearman_parts"].items()))
        if r.get("planning"):
            pl = r["planning"]
            parts = "".join(f", {k} {v:.3f}" for k, v in pl["spearman_parts"].items())
            lines.append(" " * 4 + f"planning cost (+ {pl['alpha']:g} x proprio MSE): spearman {pl['spearman']:.3f}"
                         f"{parts}, flat {pl['flat_share']:.2f}")
    return "\n".join(lines)


def write_json(result: dict[str, Any], path: str | Path) -> Path:
    """Write the landscape result as indented JSON atomically (NaN kept as ``NaN``); returns ``path``."""
    return write_text_atomic(path, json.dumps(result, indent=2, allow_nan=True))


def compose(overrides: list[str]) -> tuple[DictConfig, dict[str, Any]]:
    """The landscape config under ``overrides`` and the encoder configs to measure (selected + baselines)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from ddpwm.utils.config import register_resolvers

    register_resolvers()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = hydra_compose(config_name="landscape", overrides=overrides)
        encoders: dict[str, Any] = {}
        for name in cfg.baselines:
            if name == "pixels":
                encoders[name] = cfg.pixels
            else:  # a group option of ddpwm/conf/encoder, composed like the selected one
                base = [o for o in overrides if not (o.lstrip("+~").startswith(("encoder=", "encoder."))
                                                     or o.lstrip("+~") == "encoder")]
                encoders[name] = hydra_compose(config_name="landscape", overrides=base + [f"encoder={name}"]).encoder
        if cfg.get("encoder") is not None:  # labelled by its group option, as the baselines
            chosen = [o.split("=", 1)[1] for o in overrides if o.lstrip("+").startswith("encoder=")]
            label = chosen[-1] if chosen else DEFAULT_ENCODER
            if label in encoders:  # e.g. encoder=pixels with its own settings beside the pixels baseline
                label = f"{label}*"  # not a baseline: recorded under the encoder's own name
            encoders[label] = cfg.encoder
    return cfg, encoders


def main(argv: list[str] | None = None) -> dict[str, Any]:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    cfg, encoders = compose(list(sys.argv[1:] if argv is None else argv))
    torch.set_num_threads(int(cfg.num_threads) if cfg.get("num_threads") else torch.get_num_threads())
    result = run(cfg, encoders)
    path = write_json(result, cfg.output)
    print(format_table(result))
    print(f"wrote {path}")
    if cfg.get("record"):
        for record in landscape_records(result, cfg.get("record_seed"), cfg.get("record_minutes"),
                                        cfg.get("record_encoder")):
            append_record(cfg.record, "landscape", record)
        print(f"records added to {cfg.record}")
    return result


def landscape_records(result: dict[str, Any], seed: int | None, minutes: float | None,
                      encoder_name: str | None = None) -> list[dict[str, Any]]:
    """The ``docs/results/landscape.json`` records of a result (``ddpwm.utils.results``), one per measured
    encoder: ``encoder`` is ``pixels``, ``random`` or the selected encoder's name (``encoder_name`` when given:
    two objectives train encoders of the same shape, hence the same name); ``seed`` and ``minutes`` (its
    pretraining seed and time) belong to the selected encoder, the baselines get null."""

    def num(v: Any) -> float | None:
        return None if v is None or v != v else float(v)  # NaN (no far pairs) -> null

    out = []
    for label, r in result["encoders"].items():
        if "absent" in r:
            continue
        baseline = label in ("pixels", "random")
        name = label if baseline else str(encoder_name or r["encoder"])
        out.append({"task": str(result["env"]), "encoder": name,
                    "seed": None if baseline or seed is None else int(seed), "spearman": num(r["spearman"]),
                    "flat_far": num(r["flat_share"]), "change_share": num(r["change_share"]),
                    "minutes": None if baseline or minutes is None else float(minutes)})
    return out


if __name__ == "__main__":
    main()
