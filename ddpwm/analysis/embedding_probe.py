"""What a checkpoint's action embedding passes on of the dynamics: a linear probe of the next proprio.

    python -m ddpwm.analysis.embedding_probe --ckpt dense=zoo/pusht/dense-proprio10-112px \
        --ckpt ddpwm=zoo/pusht/ddpwm-proprio10-112px --data DATA --json docs/results/embedding_probe/pusht.json

On ``--samples`` seeded validation windows of two frames, the next frame's z-scored proprio is fitted by least
squares (with a bias) from the current z-scored proprio and the z-scored action projected onto the ``r`` leading
right-singular directions of each checkpoint's action embedding, for r = 1 .. action_dim; the first half of the
windows fits, the second half scores (MSE per proprio dim). Beside it: copying the current proprio, the proprio
alone, and the proprio with the whole action (what r = action_dim equals, the projection being a rotation).

Where the next proprio is nearly linear in (proprio, action), as for a PD-controlled agent, a model whose frozen
action embedding keeps the directions that move the proprio only among its small singular values has to resolve
them at that scale inside its tokens: the probe says how many of an embedding's leading directions it takes.
"""

from __future__ import annotations

import argparse

import torch

from ddpwm.analysis.common import markdown_table, named_paths, same_task, write_json
from ddpwm.checkpoints import checkpoint_file, read_checkpoint
from ddpwm.data.windows import validation_windows
from ddpwm.utils.io import write_text_atomic


def probe_mse(x: torch.Tensor, y: torch.Tensor) -> list[float]:
    """Least squares y ~ [x, 1] on the first half of the rows, MSE per column of y on the second half."""
    x = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], dim=1).double()  # (S, F + 1)
    y = y.double()
    n = len(x) // 2
    w = torch.linalg.lstsq(x[:n], y[:n]).solution  # (F + 1, P)
    return [float(v) for v in (x[n:] @ w - y[n:]).pow(2).mean(0)]


def probe(ckpts: dict[str, str], data: str, samples: int = 3000, seed: int = 0) -> dict:
    loaded = {name: read_checkpoint(checkpoint_file(path)) for name, path in ckpts.items()}
    metas = {name: ckpt["hyper_parameters"] for name, ckpt in loaded.items()}
    ref = same_task(metas, ckpts)  # before the windows are read
    proprio, action, nxt = [], [], []
    for win in validation_windows(data, ref, 2, samples, seed, batch_size=500):
        proprio.append(win["proprio"][:, 0].float())  # (B, P), z-scored with the checkpoint's stats
        action.append(win["action"][:, 0].float())  # (B, Da)
        nxt.append(win["proprio"][:, 1].float())
    p, a, y = torch.cat(proprio), torch.cat(action), torch.cat(nxt)
    if len(p) < 4 * (p.shape[1] + a.shape[1] + 1):
        raise ValueError(f"{data}: {len(p)} windows are too few to fit a probe of {p.shape[1] + a.shape[1]} inputs")
    out = {"samples": len(p), "seed": seed, "data": str(data),
           "baselines": {"copy_current": [float(v) for v in (p[len(p) // 2:] - y[len(p) // 2:]).pow(2).mean(0)],
                         "proprio_only": probe_mse(p, y), "proprio_and_action": probe_mse(torch.cat([p, a], 1), y)},
           "models": {}}
    for name, path in ckpts.items():
        meta = metas[name]
        weight = loaded[name]["state_dict"]["model.action_encoder.proj.weight"].float()  # (emb, Da)
        _, sv, vh = torch.linalg.svd(weight, full_matrices=False)  # vh (min(emb, Da), Da)
        out["models"][name] = {
            "checkpoint": str(path), "kind": meta["stage"],
            "action_embedding_singular_values": [float(v) for v in sv],
            "mse_by_rank": [probe_mse(torch.cat([p, a @ vh[:r].T], 1), y) for r in range(1, len(sv) + 1)],
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", action="append", required=True, metavar="NAME=PATH",
                    help="a world-model checkpoint or zoo entry (any stage with the action embedding); repeat")
    ap.add_argument("--data", required=True, help="the trajectories (the checkpoints' validation episodes are used)")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", required=True, help="where to write the result")
    args = ap.parse_args(argv)
    ckpts = named_paths(ap, args.ckpt)
    res = probe(ckpts, args.data, args.samples, args.seed)
    write_json(args.json, res)
    ranks = len(next(iter(res["models"].values()))["mse_by_rank"])
    rows = [[f"{name}, leading {r} of the action embedding", *mse]
            for name, m in res["models"].items() for r, mse in enumerate(m["mse_by_rank"], 1)]
    rows += [[k.replace("_", " "), *v] for k, v in res["baselines"].items()]
    dims = len(res["baselines"]["copy_current"])
    table = markdown_table(["inputs", *[f"next proprio dim {i} MSE" for i in range(dims)]], rows)
    write_text_atomic(str(args.json).rsplit(".", 1)[0] + ".md", f"# Linear probe of the next proprio\n\n{table}\n\n"
                      f"{res['samples']} validation windows, seed {res['seed']}; ranks 1..{ranks}\n")
    print(table)
    return res


if __name__ == "__main__":
    main()
