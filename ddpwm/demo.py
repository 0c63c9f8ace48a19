"""The main job at laptop scale: collect Wall data, train DDP-WM (localizer -> primary -> lrm), plan with CEM.

    python -m ddpwm.demo                 # about 10 minutes on a laptop-class CPU
    python -m ddpwm.demo --quick         # a minute: the same pipeline, shrunk (what the slow test runs)

Steps, each the command a user would run:
  1. ``ddpwm.data.collect``: random-policy Wall episodes (DINO-WM's Wall data, fewer of them) -> MCAP shards;
  2. ``train.py stage=all``: the three DDP-WM stages in turn, each loading and freezing the previous one;
  3. ``ddpwm.planning.evaluate_checkpoint`` (what plan.py runs): seeded closed-loop CEM episodes, results.json
     and videos.

Scale, so that it finishes on a CPU: the encoder is a small DINOv2-architecture ViT with seeded random weights
("dinov2-random-init": the pretrained DINOv2 cannot be downloaded here) at 56 px (4 x 4 patches of 14 px), the
world model is shrunk (2-layer localizer and primary), the planner uses 100 samples x 5 iterations instead of
300 x 10. The printed success rate is for these settings and its step budget; it is not the paper's number.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]


@dataclass
class DemoScale:
    """Sizes of one demo run."""

    train_episodes: int = 300
    episode_length: int = 50
    img_size: int = 56
    epochs: tuple[int, int, int] = (3, 4, 3)  # localizer, primary, lrm
    train_batches: int = 60  # per epoch
    plan_episodes: int = 10
    num_samples: int = 100
    num_elites: int = 10
    iterations: int = 5
    step_budget: int = 50  # env steps (2 decisions of 5 x frameskip 5)


QUICK = DemoScale(train_episodes=16, episode_length=30, epochs=(1, 1, 1), train_batches=3, plan_episodes=2,
                  num_samples=16, num_elites=4, iterations=2, step_budget=25)

#: train.py overrides of the demo (model and encoder shrunk to CPU size; see the module docstring)
MODEL_OVERRIDES = [
    "encoder=random",
    "++encoder.arch={hidden_size:64,num_hidden_layers:2,num_attention_heads:4,intermediate_size:128}",
    "model.fusion.heads=2",
    "model.localizer.proj_dim=32",
    "model.localizer.depth=2",
    "model.localizer.heads=2",
    "model.localizer.head_dim=16",
    "model.primary.depth=2",
    "model.primary.heads=4",
    "model.primary.head_dim=16",
    "model.primary.mlp_dim=256",
    "model.primary.k_min=4",
    "model.lrm.heads=2",
]


def run_stage_chain(out: Path, data_dir: Path, scale: DemoScale, seed: int) -> Path:
    """``train.py stage=<s>`` for localizer, primary, lrm (separate processes, as a user runs them);
    returns the best lrm checkpoint."""
    from ddpwm.training.checkpoints import best_checkpoint, stage_checkpoint_dir

    common = [
        "env=wall", f"data.data_dir={data_dir}", f"encoder.image_size={scale.img_size}",
        "experiment_name=demo_wall", f"paths.output_root={out / 'train'}", "logger=csv", f"seed={seed}",
        "trainer=cpu", f"++trainer.limit_train_batches={scale.train_batches}", "++trainer.limit_val_batches=10",
        "trainer.log_every_n_steps=10", "++trainer.enable_model_summary=false", "callbacks.progress_bar.refresh_rate=0",
        "data.use_cache=true", "data.progress=false", "data.batch_size=32", *MODEL_OVERRIDES,
    ]
    for stage, epochs in zip(("localizer", "primary", "lrm"), scale.epochs):
        t0 = time.perf_counter()
        print(f"[demo] train {stage} ({epochs} epochs x {scale.train_batches} batches) ...", flush=True)
        cmd = [sys.executable, str(REPO / "train.py"), f"stage={stage}", f"trainer.max_epochs={epochs}", *common]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-8000:])
            raise RuntimeError(f"train.py stage={stage} failed (exit {proc.returncode}); command: {' '.join(cmd)}")
        print(f"[demo]   done in {time.perf_counter() - t0:.0f} s", flush=True)
    return best_checkpoint(stage_checkpoint_dir(out / "train" / "demo_wall", "lrm"))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m ddpwm.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="outputs/demo", help="output folder (data, train, plan)")
    parser.add_argument("--quick", action="store_true", help="a tiny run of the same pipeline (about a minute)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

    from ddpwm.data.collect import collect
    from ddpwm.planning.cem import CEMPlanner
    from ddpwm.planning.evaluate import evaluate_checkpoint, summary

    scale = QUICK if args.quick else DemoScale()
    out = Path(args.out).resolve()
    t_start = time.perf_counter()

    data_dir = out / "data" / f"wall-{scale.train_episodes}x{scale.episode_length}-{scale.img_size}px-seed{args.seed}"
    print(f"[demo] 1/3 collect {scale.train_episodes} Wall episodes of {scale.episode_length} steps -> {data_dir}",
          flush=True)
    collect(env="wall", episodes=scale.train_episodes, output_dir=data_dir, episode_length=scale.episode_length,
            env_kwargs={"img_size": scale.img_size}, workers=0, seed=args.seed, progress=False)

    print("[demo] 2/3 train DDP-WM: localizer -> primary -> lrm", flush=True)
    ckpt = run_stage_chain(out, data_dir, scale, args.seed)

    print(f"[demo] 3/3 plan {scale.plan_episodes} Wall episodes with CEM ({scale.num_samples} samples, "
          f"{scale.iterations} iterations, horizon 5, step budget {scale.step_budget} env steps)", flush=True)
    env = OmegaConf.to_container(OmegaConf.load(REPO / "conf" / "env" / "wall.yaml"), resolve=True)
    env["kwargs"]["img_size"] = scale.img_size
    planner = CEMPlanner(horizon=5, num_samples=scale.num_samples, num_elites=scale.num_elites,
                         iterations=scale.iterations, seed=99)
    plan_dir = out / "plan"
    results = evaluate_checkpoint(ckpt, env, planner, plan_dir, episodes=scale.plan_episodes, seed=99,
                                  step_budget=scale.step_budget, batch_episodes=scale.plan_episodes,
                                  record_videos=3, progress=True)
    minutes = (time.perf_counter() - t_start) / 60
    print(f"\n[demo] Wall, DDP-WM ({results['encoder']} encoder, CPU demo scale): {summary(results)}")
    print(f"[demo] results: {plan_dir / 'results.json'}")
    print(f"[demo] videos:  {plan_dir / 'videos'}  (real | goal, side by side)")
    print(f"[demo] checkpoints: {out / 'train' / 'demo_wall'}  -- plan again with:")
    print(f"         python plan.py ckpt={ckpt} env=wall env.kwargs.img_size={scale.img_size}")
    print(f"[demo] total {minutes:.1f} min")
    return results


if __name__ == "__main__":
    main()
