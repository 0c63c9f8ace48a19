"""The main job at laptop scale: collect Wall data, pretrain the encoder, train DDP-WM, plan with CEM.

    python -m ddpwm.demo                 # under 15 minutes on this project's 2-core CPU (docs/reproduction.md)
    python -m ddpwm.demo --quick         # under a minute: the same pipeline, shrunk (what the slow test runs)

Steps, each the command a user would run (``experiment=wall_cpu``, docs/reproduction.md):
  1. ``ddpwm.data.collect``: random-policy Wall episodes (DINO-WM's Wall data, fewer of them) -> MCAP shards,
     and a few held-out episodes the goals come from;
  2. ``pretrain.py experiment=wall_cpu``: the project's self-supervised ViT patch encoder on the collected
     frames and actions only, written as ``encoder.pt`` (DINOv2's weights cannot be downloaded here);
  3. ``train.py experiment=wall_cpu stage=<s>`` for localizer -> primary -> lrm, each loading and freezing the
     previous one, on the frozen encoder;
  4. ``ddpwm.planning.evaluate_checkpoint`` (what plan.py runs): seeded closed-loop CEM episodes whose goal is
     the state 5 model steps (25 env steps) along a held-out trajectory (DINO-WM's Push-T protocol; a start
     that already meets its goal is drawn again, so doing nothing solves none), results.json and videos;
  5. one CEM decision timed side by side for the trained DDP-WM and a dense model of the same scale (randomly
     initialised: timed, not trained), ``decision_time.json``.

Scale, so that it finishes on a CPU (``DemoScale``): the encoder at 64 px (8 x 8 patches), 800 steps; the world
model of ``experiment=wall_cpu`` trained 5 / 6 / 5 epochs (bf16 autocast where the CPU has bf16 units); CEM 100 samples x 5 iterations
instead of 300 x 10, re-planning after every model step (receding horizon; DINO-WM executes all 5 planned steps)
within a 50-env-step budget. The printed success rate is for these settings; it is not the paper's number.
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
    """Sizes of one demo run (the model itself is experiment=wall_cpu's: ddpwm/conf/experiment/cpu.yaml)."""

    train_episodes: int = 300
    heldout_episodes: int = 20  # goals come from these (never trained on)
    episode_length: int = 50
    image_size: int = 64  # the pretrained encoder's input (8 x 8 patches of 8 px)
    encoder_steps: int = 800  # self-supervised encoder pretraining (pretrain.py)
    epochs: tuple[int, int, int] = (5, 6, 5)  # localizer, primary, lrm (experiment=wall_cpu: early stopping)
    train_batches: int | None = None  # per epoch; None: the whole training split (~190 batches of 32)
    plan_episodes: int = 10
    num_samples: int = 100
    num_elites: int = 10
    iterations: int = 5
    step_budget: int = 50  # env steps
    n_exec: int = 1  # model steps executed per decision (receding horizon: replan after every model step)
    # Lightning trainer precision of pretraining and training; auto: bf16 autocast where the CPU has bf16 units
    # (AMX / AVX512-BF16), fp32 elsewhere (ddpwm.models.precision.training_precision)
    precision: str = "auto"
    # torch threads of pretraining and training; None: torch's default (every core). The CPU experiments' one
    # thread (cpu.yaml) is for cores shared between jobs; the demo runs alone.
    torch_threads: int | None = None
    goal_horizon: int = 5  # goals: the state 5 model steps (25 env steps) along a held-out trajectory


QUICK = DemoScale(train_episodes=16, heldout_episodes=4, episode_length=30, encoder_steps=10, epochs=(1, 1, 1),
                  train_batches=3, plan_episodes=2, num_samples=16, num_elites=4, iterations=2, step_budget=10)


def _run(script: str, args: list[str], what: str, label: str) -> None:
    """One ``<script> <args>`` process (train.py or pretrain.py), as a user runs it; its output is shown only if
    it fails."""
    t0 = time.perf_counter()
    print(f"[demo] {what} ({label}) ...", flush=True)
    cmd = [sys.executable, str(REPO / script), *args]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-8000:])
        raise RuntimeError(f"{script} ({what}) failed (exit {proc.returncode}); command: {' '.join(cmd)}")
    print(f"[demo]   done in {time.perf_counter() - t0:.0f} s", flush=True)


def _common(out: Path, data_dir: Path, scale: DemoScale, seed: int) -> list[str]:
    from ddpwm.models.precision import training_precision

    return [
        "experiment=wall_cpu", f"data.data_dir={data_dir}", f"encoder.image_size={scale.image_size}",
        f"env.kwargs.image_size={scale.image_size}", "experiment_name=demo_wall", f"paths.output_root={out / 'train'}",
        "logger=csv", f"seed={seed}", "trainer.log_every_n_steps=10", "++trainer.enable_model_summary=false",
        "callbacks.progress_bar.refresh_rate=0", "data.progress=false",
        f"trainer.precision={training_precision(scale.precision)}",
        f"torch_threads={'null' if scale.torch_threads is None else scale.torch_threads}",
    ]


def pretrain_encoder(out: Path, data_dir: Path, scale: DemoScale, seed: int) -> Path:
    """``pretrain.py experiment=wall_cpu``: the self-supervised ViT patch encoder on the collected frames and
    actions (ddpwm/conf/pretrain.yaml); returns its ``encoder.pt``."""
    _run("pretrain.py", [*_common(out, data_dir, scale, seed), f"trainer.max_steps={scale.encoder_steps}",
                         "++trainer.limit_val_batches=5"], "pretrain the encoder", f"{scale.encoder_steps} steps")
    return out / "train" / "demo_wall" / "encoder" / "encoder.pt"


def run_stage_chain(out: Path, data_dir: Path, scale: DemoScale, seed: int) -> Path:
    """``train.py experiment=wall_cpu stage=<s>`` for localizer, primary, lrm on the frozen pretrained encoder
    (found in the experiment's encoder folder); returns the best lrm checkpoint."""
    from ddpwm.checkpoints import best_checkpoint, stage_checkpoint_dir

    common = [*_common(out, data_dir, scale, seed), "++trainer.limit_val_batches=10"]
    if scale.train_batches is not None:
        common.append(f"++trainer.limit_train_batches={scale.train_batches}")
    for stage, epochs in zip(("localizer", "primary", "lrm"), scale.epochs):
        batches = "all" if scale.train_batches is None else scale.train_batches
        _run("train.py", [f"stage={stage}", *common, f"trainer.max_epochs={epochs}"], f"train {stage}",
             f"{epochs} epochs x {batches} batches")
    return best_checkpoint(stage_checkpoint_dir(out / "train" / "demo_wall", "lrm"))


def decision_time_vs_dense(ckpt: Path, scale: DemoScale, changed: float, dtype: str, reps: int = 3) -> dict:
    """One CEM decision of the demo's size (all its episodes at once), timed side by side in this process for the
    trained DDP-WM, its localizer flagging ``changed`` patches per frame (the mean it flagged while planning), and
    for a dense model of the same scale (``model.dense`` of ``experiment=wall_cpu``), randomly initialised: only
    timed, not trained (``ddpwm.bench.planning``). One CEM iteration is timed (median of ``reps``, the models
    alternating) and multiplied by the iterations: every iteration is the same batched rollout."""
    import statistics

    from ddpwm.bench.common import cpu_dense_layers, same_scale_dense
    from ddpwm.bench.planning import Setting, decision_times
    from ddpwm.checkpoints import load_world_model
    from ddpwm.models.precision import dtype_name, inference_copy, resolve_dtype

    wm, _ = load_world_model(ckpt, attach_encoder=False)
    layers = cpu_dense_layers()
    torch_dtype = resolve_dtype(dtype)
    models = {"ddpwm": inference_copy(wm, torch_dtype), "dense": inference_copy(same_scale_dense(wm, layers), torch_dtype)}
    setting = Setting("demo", samples=scale.num_samples, elites=scale.num_elites, horizon=5,
                      iterations=scale.iterations, episodes=scale.plan_episodes, changed=max(1, round(changed)))
    times = decision_times(models, setting, setting.samples, 1, reps)
    decision = {k: statistics.median(v) * setting.iterations for k, v in times.items()}
    return {"dtype": dtype_name(torch_dtype), "episodes": setting.episodes, "samples": setting.samples,
            "iterations": setting.iterations, "timed_iterations": 1, "horizon": setting.horizon,
            "changed_patches": setting.changed, "ddpwm_k": max(setting.changed, wm.cfg.primary.k_min), "reps": reps,
            "iteration_seconds": times, "ddpwm_s": decision["ddpwm"], "dense_s": decision["dense"],
            "dense_trained": False, "speedup": decision["dense"] / decision["ddpwm"]}


def record_rows(path: str, results: dict, env: dict, settings, heldout_dir: Path, seed: int) -> None:
    """The demo's rows of the planning results (setting ``demo``): its DDP-WM (seed ``seed``) and doing nothing on
    the same instances (``ddpwm.analysis.oracle_plan.do_nothing``), whose row carries the seed too: the demo's
    seed also draws its held-out episodes, so each seed has its own goals."""
    from ddpwm.analysis.oracle_plan import do_nothing
    from ddpwm.data import TrajectoryDataset
    from ddpwm.planning.evaluate import planning_record, results_record
    from ddpwm.utils.results import append_record

    append_record(path, "planning", results_record("wall", results, setting="demo", seed=seed))
    nothing = do_nothing("wall", env["kwargs"], settings, TrajectoryDataset(heldout_dir), env["frameskip"] * env["goal_horizon"])
    append_record(path, "planning", planning_record("wall", "nothing", nothing["episodes"], setting="demo",
                                                    chamfer=False, seed=seed))
    print(f"[demo] records: {path}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m ddpwm.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="outputs/demo", help="output folder (data, train, plan)")
    parser.add_argument("--quick", action="store_true", help="a tiny run of the same pipeline (about a minute)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--record", default=None, help="a results file (docs/results/planning.json) to add the "
                        "demo's rows to: DDP-WM and doing nothing on the same goals, setting 'demo'")
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

    from ddpwm.conf import config_dir
    from ddpwm.data.collect import collect
    from ddpwm.planning.cem import CEMPlanner
    from ddpwm.planning.config import EvalConfig
    from ddpwm.planning.evaluate import evaluate_checkpoint, summary
    from ddpwm.utils.io import write_json_atomic

    scale = QUICK if args.quick else DemoScale()
    out = Path(args.out).resolve()
    t_start = time.perf_counter()

    data_dir = out / "data" / f"wall-{scale.train_episodes}x{scale.episode_length}-{scale.image_size}px-seed{args.seed}"
    print(f"[demo] 1/4 collect {scale.train_episodes} Wall episodes of {scale.episode_length} steps -> {data_dir}",
          flush=True)
    collect(env="wall", episodes=scale.train_episodes, output_dir=data_dir, episode_length=scale.episode_length,
            env_kwargs={"image_size": scale.image_size}, workers=0, seed=args.seed, progress=False)
    heldout_dir = data_dir.with_name(data_dir.name + "-heldout")
    collect(env="wall", episodes=scale.heldout_episodes, output_dir=heldout_dir, episode_length=scale.episode_length,
            env_kwargs={"image_size": scale.image_size}, workers=0, seed=args.seed + 1, progress=False)

    print("[demo] 2/4 pretrain the self-supervised encoder on the collected data", flush=True)
    pretrain_encoder(out, data_dir, scale, args.seed)

    print("[demo] 3/4 train DDP-WM on the frozen encoder: localizer -> primary -> lrm", flush=True)
    ckpt = run_stage_chain(out, data_dir, scale, args.seed)

    print(f"[demo] 4/4 plan {scale.plan_episodes} Wall episodes with CEM ({scale.num_samples} samples, "
          f"{scale.iterations} iterations, horizon 5, step budget {scale.step_budget} env steps; goals "
          f"{scale.goal_horizon} model steps along held-out trajectories)", flush=True)
    env = OmegaConf.to_container(OmegaConf.load(config_dir() / "env" / "wall.yaml"), resolve=True)
    env["kwargs"]["image_size"] = scale.image_size
    env["goal_horizon"] = scale.goal_horizon
    settings = EvalConfig.default(episodes=scale.plan_episodes, step_budget=scale.step_budget, n_exec=scale.n_exec,
                                  batch_episodes=scale.plan_episodes, max_rollout_batch=None, record_videos=3,
                                  progress=True)
    planner = CEMPlanner(horizon=5, num_samples=scale.num_samples, num_elites=scale.num_elites,
                         iterations=scale.iterations, seed=settings.seed)
    plan_dir = out / "plan"
    # the demo trains its model anew each time: its plan starts over rather than resume another model's episodes
    results = evaluate_checkpoint(ckpt, env, planner, plan_dir, settings, dataset=heldout_dir, resume=False)
    timing = decision_time_vs_dense(ckpt, scale, results["changed_mean"], settings.dtype)
    write_json_atomic(plan_dir / "decision_time.json", timing)
    if args.record:
        record_rows(args.record, results, env, settings, heldout_dir, args.seed)
    minutes = (time.perf_counter() - t_start) / 60
    print(f"\n[demo] Wall, DDP-WM ({results['encoder']} encoder, CPU demo scale): {summary(results)}")
    print(f"[demo] one decision ({timing['episodes']} episodes x {timing['samples']} samples x {timing['iterations']} "
          f"iterations, horizon 5, {timing['dtype']}; one iteration timed x {timing['iterations']}, median of "
          f"{timing['reps']}, side by side): DDP-WM "
          f"{timing['ddpwm_s']:.2f} s at k = {timing['ddpwm_k']}, dense model of the same scale {timing['dense_s']:.2f} s "
          f"(randomly initialised: only timed, not trained) -> DDP-WM {timing['speedup']:.2f}x")
    print(f"[demo] results: {plan_dir / 'results.json'}")
    print(f"[demo] videos:  {plan_dir / 'videos'}  (real | goal, side by side)")
    print(f"[demo] checkpoints: {out / 'train' / 'demo_wall'}  -- plan again with:")
    print(f"         python plan.py ckpt={ckpt} env=wall env.kwargs.image_size={scale.image_size} "
          f"env.goal_horizon={scale.goal_horizon} dataset={heldout_dir} planner.num_samples={scale.num_samples} "
          f"planner.num_elites={scale.num_elites} planner.iterations={scale.iterations} "
          f"eval.episodes={scale.plan_episodes} eval.step_budget={scale.step_budget} eval.n_exec={scale.n_exec} "
          f"eval.max_rollout_batch=null")
    print(f"[demo] total {minutes:.1f} min")
    return results


if __name__ == "__main__":
    main()
