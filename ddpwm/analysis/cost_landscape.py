"""MPC cost landscape around a successful action sequence, naive sparse vs DDP-WM (paper Figure 5).

    python -m ddpwm.analysis.cost_landscape --ckpt naive_sparse=outputs/pusht/primary/checkpoints/last.ckpt \
        --ckpt ddpwm=outputs/pusht/lrm/checkpoints/last.ckpt --data data/pusht --out runs/landscape

A "successful" sequence: the ``--horizon`` recorded model-step actions of a validation window, which reach that
window's last frame -- the goal -- in the real env by construction. As in Section 4.4, the first H - 1 actions
are kept and the last one is perturbed: 1-D scans along each env-action axis (the axis offset added to every
frameskip sub-step of the last model step, in z-scored action units) and a 2-D grid over the first two axes.
Each point's cost is the planner's objective (``rollout_cost``: ``goal_cost`` of the last predicted frame
against the goal embedding): ``--alpha`` weighs its proprio term, measured in ``--proprio-space`` (as plan.py's
``eval.proprio_space``); ``--cost-mask`` adds the sparse MPC cost mask of Eq. 4, normalised by ``--mask-norm``.

Ruggedness, per model, averaged over ``--windows`` windows (the plots show the first):
* ``tv_ratio``: total variation of each 1-D scan over that of the monotone-to-the-minimum curve with the same
  end points and minimum; 1 = a single funnel, larger = bumps.
* ``local_minima``: strict local minima (8-neighbourhood) inside the 2-D grid; 1 = one basin.
* ``argmin_offset``: distance of the 2-D grid's minimum from the unperturbed action (0 = the true action).
Writes ``landscape_1d.png``, ``landscape_2d.png``, ``cost_landscape.json`` and ``.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from ddpwm.analysis.common import markdown_table, named_paths, run_dir, save_figure, write_json
from ddpwm.checkpoints import load_world_model
from ddpwm.data.windows import validation_windows
from ddpwm.planning.config import EvalConfig
from ddpwm.planning.cost import cost_mask
from ddpwm.planning.rollout import PROPRIO_SPACES, rollout_cost
from ddpwm.utils.io import write_text_atomic


def tv_ratio(c: np.ndarray) -> float:
    """Total variation of a 1-D scan / (|c[0] - min| + |c[-1] - min|); 1 for a single funnel."""
    tv = float(np.abs(np.diff(c)).sum())
    ideal = float(abs(c[0] - c.min()) + abs(c[-1] - c.min()))
    return tv / ideal if ideal > 0 else (1.0 if tv == 0 else math.inf)


def local_minima(grid: np.ndarray) -> int:
    """Strict local minima of a 2-D array among its interior points (8-neighbourhood)."""
    g = grid
    n = 0
    for i in range(1, g.shape[0] - 1):
        for j in range(1, g.shape[1] - 1):
            nb = np.delete(g[i - 1 : i + 2, j - 1 : j + 2].reshape(-1), 4)
            n += int((g[i, j] < nb).all())
    return n


class Scanner:
    """The cost of perturbed last actions for one world model and one validation window."""

    def __init__(self, wm, meta, win: dict, h: int, horizon: int, alpha: float, use_mask: bool, batch_size: int,
                 proprio_space: str = "embedding", mask_norm: str = "masked"):
        hw = int(meta["data"]["num_hist"])
        vis, pro, act = win["visual"][:1], win["proprio"][:1], win["action"][:1]
        self.fs = int(meta["data"]["frameskip"])
        with torch.no_grad():
            self.z0 = wm.encode(vis[:, h - hw : h], pro[:, h - hw : h])
            self.goal = wm.encode(vis[:, -1:], pro[:, -1:])  # (1, 1, ...)
        self.hist = act[:, h - hw : h - 1] if hw > 1 else None
        self.base = act[:, h - 1 : h - 1 + horizon]  # (1, H, Da)
        self.mask = None
        if use_mask:
            imgs = vis[:, [h - 1, -1]].permute(0, 1, 3, 4, 2)  # (1, 2, S, S, 3)
            mask_cfg = EvalConfig.default().cost_mask  # the planner's mask settings (ddpwm/conf/eval/default.yaml)
            self.mask = cost_mask(imgs[:, 0], imgs[:, 1], wm.cfg.grid, mask_cfg.threshold, mask_cfg.dilation)
        # the planner's objective for this one problem: actions (1, M, H, Da) -> costs (1, M)
        self.cost = rollout_cost(wm, self.z0, self.goal, self.mask, alpha, self.hist, batch_size, mask_norm,
                                 proprio_space)

    def direction(self, axis: int) -> torch.Tensor:
        """(Da,) the env-action axis ``axis`` in every frameskip sub-step of a model-step action."""
        A = self.base.shape[-1] // self.fs
        d = torch.zeros(self.fs, A)
        d[:, axis] = 1.0
        return d.reshape(-1)

    @torch.no_grad()
    def costs(self, offsets: torch.Tensor) -> np.ndarray:
        """offsets (M, Da) added to the last action -> costs (M,)."""
        actions = self.base.repeat(len(offsets), 1, 1)  # (M, H, Da)
        actions[:, -1] += offsets
        return self.cost(actions[None]).reshape(-1).numpy()


def scan(ckpts: dict[str, str], data: str, windows: int = 4, grid: int = 21, radius: float = 2.0, horizon: int = 5,
         alpha: float = 1.0, use_mask: bool = False, seed: int = 0, batch_size: int = 128,
         proprio_space: str = "embedding", mask_norm: str = "masked") -> dict:
    models = {name: load_world_model(path) for name, path in ckpts.items()}
    ref = next(iter(models.values()))[1]
    h = max(int(m["data"]["num_hist"]) for _, m in models.values())
    ticks = torch.linspace(-radius, radius, grid)
    out = {"offsets": ticks.tolist(), "models": {}, "settings": dict(windows=windows, grid=grid, radius=radius,
           horizon=horizon, alpha=alpha, cost_mask=use_mask, seed=seed, proprio_space=proprio_space,
           mask_norm=mask_norm)}
    for name, (wm, meta) in models.items():
        rec = {"scans_1d": [], "grid_2d": None, "tv_ratio": [], "local_minima": [], "argmin_offset": []}
        for w, win in enumerate(validation_windows(data, ref, h + horizon, windows, seed, batch_size=1)):
            sc = Scanner(wm, meta, win, h, horizon, alpha, use_mask, batch_size, proprio_space, mask_norm)
            A = sc.base.shape[-1] // sc.fs
            scans = [sc.costs(ticks[:, None] * sc.direction(a)) for a in range(A)]
            dx, dy = sc.direction(0), sc.direction(min(1, A - 1))
            gx, gy = torch.meshgrid(ticks, ticks, indexing="ij")
            surf = sc.costs(gx.reshape(-1, 1) * dx + gy.reshape(-1, 1) * dy).reshape(grid, grid)
            rec["tv_ratio"].append(float(np.mean([tv_ratio(s) for s in scans])))
            rec["local_minima"].append(local_minima(surf))
            i, j = np.unravel_index(surf.argmin(), surf.shape)
            rec["argmin_offset"].append(float(math.hypot(ticks[i], ticks[j])))
            if w == 0:
                rec["scans_1d"] = [s.tolist() for s in scans]
                rec["grid_2d"] = surf.tolist()
        rec["summary"] = {k: float(np.mean(rec[k])) for k in ("tv_ratio", "local_minima", "argmin_offset")}
        out["models"][name] = rec
    return out


def plot(res: dict, out_dir) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ticks = np.asarray(res["offsets"])
    names = list(res["models"])
    n_axes = len(res["models"][names[0]]["scans_1d"])
    fig, axes = plt.subplots(1, n_axes, figsize=(5 * n_axes, 3.6), squeeze=False)
    for a in range(n_axes):
        ax = axes[0, a]
        for name in names:
            ax.plot(ticks, res["models"][name]["scans_1d"][a], marker=".", label=name)
        ax.axvline(0.0, color="grey", lw=0.8, ls="--")
        ax.set_xlabel(f"offset of last action, env axis {a} (z-scored units)")
        ax.set_ylabel("MPC cost")
        ax.legend()
    fig.suptitle("1-D cost scans around a successful action sequence")
    p1 = save_figure(fig, out_dir / "landscape_1d.png")
    plt.close(fig)
    fig = plt.figure(figsize=(5.5 * len(names), 4.5))
    gx, gy = np.meshgrid(ticks, ticks, indexing="ij")
    for k, name in enumerate(names):
        ax = fig.add_subplot(1, len(names), k + 1, projection="3d")
        ax.plot_surface(gx, gy, np.asarray(res["models"][name]["grid_2d"]), cmap="viridis", linewidth=0)
        s = res["models"][name]["summary"]
        ax.set_title(f"{name}: {s['local_minima']:.1f} local minima, TV ratio {s['tv_ratio']:.2f}")
        ax.set_xlabel("axis 0 offset")
        ax.set_ylabel("axis 1 offset")
        ax.set_zlabel("cost")
    p2 = save_figure(fig, out_dir / "landscape_2d.png")
    plt.close(fig)
    return [p1, p2]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", action="append", required=True, metavar="NAME=PATH")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--windows", type=int, default=4)
    ap.add_argument("--grid", type=int, default=21)
    ap.add_argument("--radius", type=float, default=2.0)
    ap.add_argument("--horizon", type=int, default=5)
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--cost-mask", action="store_true")
    ap.add_argument("--mask-norm", choices=["masked", "all"], default="masked",
                    help="the masked error over the masked patches |M| (plan.py's default) or all N (Eq. 4)")
    ap.add_argument("--proprio-space", choices=list(PROPRIO_SPACES), default="embedding",
                    help="where the proprio term is measured, as plan.py's eval.proprio_space")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=128)
    args = ap.parse_args(argv)
    ckpts = named_paths(ap, args.ckpt)
    res = scan(ckpts, args.data, args.windows, args.grid, args.radius, args.horizon, args.alpha, args.cost_mask,
               args.seed, args.batch_size, args.proprio_space, args.mask_norm)
    out = run_dir(args.out)
    plot(res, out)
    write_json(out / "cost_landscape.json", res)
    rows = [[n, r["summary"]["tv_ratio"], r["summary"]["local_minima"], r["summary"]["argmin_offset"]]
            for n, r in res["models"].items()]
    table = markdown_table(["model", "1-D TV ratio (1 = funnel)", "2-D local minima", "2-D argmin offset"], rows)
    write_text_atomic(out / "cost_landscape.md", f"# Cost landscape (Figure 5)\n\n{table}\n\n{res['settings']}\n")
    print(table)
    return res


if __name__ == "__main__":
    main()
