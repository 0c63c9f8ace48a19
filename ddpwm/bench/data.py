"""Data-layer throughput: ``python -m ddpwm.bench.data``.

Prints (and writes as JSON with ``--out``) what it measured:

- windows/s delivered by ``TrajectoryDataModule`` at batch 64, frameskip 5, from the feature cache (tokens
  (B, T, 196, 384) float16 for DINO-WM's Push-T window T = 3 + 1 and its Wall window T = 1 + 1), from the uint8
  frame cache (images (B, 4, 3, 196, 196)) and decoded from the MCAP files, with 0 and ``--workers`` workers;
- collection episodes/s per task (the envs that import here), in this process and through ``collect`` with
  spawn workers.

The feature cache is filled by a patch-embedding stand-in with DINOv2 ViT-S/14's output shape (196 x 384 at
196 px) unless ``--encoder dinov2`` builds the real architecture (random init, slow on CPU); serving speed
depends only on the token shape, not on the encoder that made them.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TASKS = ("wall", "pointmaze", "pusht", "rope", "granular")


class PatchEmbedStandIn(torch.nn.Module):
    """Seeded 14 x 14 patch embedding: DINOv2 ViT-S/14's token shape without its cost."""

    def __init__(self, image_size: int = 196, patch_size: int = 14, embed_dim: int = 384):
        super().__init__()
        self.image_size, self.patch_size, self.embed_dim = image_size, patch_size, embed_dim
        self.num_patches = (image_size // patch_size) ** 2
        self.name = "patch-embed-standin"
        torch.manual_seed(0)
        self.proj = torch.nn.Conv2d(3, embed_dim, patch_size, patch_size)
        self.eval().requires_grad_(False)

    def cache_key(self) -> str:
        return f"{self.name}-s{self.image_size}-p{self.patch_size}-d{self.embed_dim}-seed0"

    def forward(self, images):  # (B, 3, H, W) uint8 -> (B, N, D)
        x = images.float() / 255.0
        x = torch.nn.functional.interpolate(x, size=(self.image_size,) * 2, mode="bilinear")
        return self.proj(x).flatten(2).transpose(1, 2)


def windows_per_second(dm, seconds: float) -> tuple[float, int]:
    """Iterate the training loader for about ``seconds`` (after one warm-up batch); windows/s and batches."""
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)
    n = batches = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        n += len(b["action"])
        batches += 1
    return n / (time.perf_counter() - t0), batches


def copy_ceiling(batch: int, num_frames: int, tokens: tuple[int, int], seconds: float) -> float:
    """Windows/s if serving a batch cost nothing but copying its float16 token rows once (memory bandwidth)."""
    src = np.ones((batch * num_frames * 4, *tokens), np.float16)  # a few batches' worth, out of cache lines
    dst = np.empty((batch * num_frames, *tokens), np.float16)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        k = n % 4
        np.copyto(dst, src[k * len(dst):(k + 1) * len(dst)])
        n += 1
    return n * batch / (time.perf_counter() - t0)


def bench_loader(data_dir: Path, encoder, workers: int, seconds: float, batch: int) -> list[dict]:
    from ddpwm.datamodules import TrajectoryDataModule

    rows = []
    common = dict(num_pred=1, frameskip=5, batch_size=batch, progress=False, val_fraction=0.1)
    modes = {  # name -> (DataModule arguments, num_hist)
        "feature cache (tokens) T=4": (dict(encoder=encoder, use_cache=True), 3),
        "feature cache (tokens) T=2": (dict(encoder=encoder, use_cache=True), 1),
        "frame cache (images) T=4": (dict(encoder=encoder, image_size=encoder.image_size), 3),
        "mcap decode (images) T=4": (dict(encoder=encoder, image_size=encoder.image_size, image_cache=False), 3),
    }
    for name, (kw, num_hist) in modes.items():
        for nw in sorted({0, workers}):
            dm = TrajectoryDataModule(data_dir, num_workers=nw, num_hist=num_hist, **common, **kw)
            t0 = time.perf_counter()
            dm.setup()
            setup_s = time.perf_counter() - t0
            wps, batches = windows_per_second(dm, seconds if "mcap" not in name else seconds / 2)
            shapes = {k: list(v.shape) for k, v in dm.train_set[list(range(2))].items()}
            rows.append({"source": name, "num_workers": nw, "batch_size": batch, "windows_per_s": round(wps, 1),
                         "batches": batches, "setup_s": round(setup_s, 2), "shapes_b2": shapes})
            print(f"{name:28s} workers={nw}  {wps:10.1f} windows/s  ({batches} batches of {batch}; "
                  f"setup {setup_s:.1f} s)", flush=True)
    for T in (4, 2):
        ceiling = copy_ceiling(batch, T, (encoder.num_patches, encoder.embed_dim), seconds / 2)
        rows.append({"source": f"memcpy ceiling T={T}", "num_workers": 0, "batch_size": batch,
                     "windows_per_s": round(ceiling, 1)})
        print(f"{'memcpy ceiling T=' + str(T):28s}            {ceiling:10.1f} windows/s  (one copy of the float16 "
              f"token rows, the floor of any loader)", flush=True)
    return rows


def bench_collection(tasks, episodes: int, workers: int, image_size: int, tmp: Path) -> list[dict]:
    from omegaconf import OmegaConf

    from ddpwm.data.collect import collect, make_env, rollout
    from ddpwm.envs import env_id

    from ddpwm.conf import config_dir

    conf_dir = config_dir() / "env"
    rows = []
    for task in tasks:
        cfg = OmegaConf.load(conf_dir / f"{task}.yaml")
        kwargs = {**OmegaConf.to_container(cfg.kwargs), "image_size": image_size}
        length = int(cfg.episode_length)
        try:
            t0 = time.perf_counter()
            env = make_env(env_id(task), kwargs)
            env.reset(seed=0)
            make_s = time.perf_counter() - t0
        except Exception as e:  # an env not written yet, or a missing optional dependency
            print(f"{task:10s} skipped: {type(e).__name__}: {e}", flush=True)
            rows.append({"task": task, "skipped": f"{type(e).__name__}: {e}"})
            continue
        try:
            t0 = time.perf_counter()
            for i in range(episodes):
                rollout(env, i, 0, length)
            inproc = episodes / (time.perf_counter() - t0)
            env.close()
            rates = {}
            for nw in (0, workers):
                t0 = time.perf_counter()
                collect(task, episodes, tmp / f"collect_{task}_w{nw}", episode_length=length, env_kwargs=kwargs,
                        shard_size=max(1, episodes // max(nw, 1)), workers=nw, seed=0,
                        frameskip=int(cfg.frameskip), progress=False)
                rates[nw] = episodes / (time.perf_counter() - t0)
        except Exception as e:  # report the task's failure and go on with the others
            print(f"{task:10s} failed: {type(e).__name__}: {str(e).strip().splitlines()[-1]}", flush=True)
            rows.append({"task": task, "failed": f"{type(e).__name__}: {e}"})
            continue
        rows.append({"task": task, "episode_length": length, "image_size": image_size, "episodes": episodes,
                     "env_make_s": round(make_s, 2), "rollout_eps_per_s": round(inproc, 3),
                     "collect_eps_per_s_in_process": round(rates[0], 3),
                     f"collect_eps_per_s_{workers}_spawn_workers": round(rates[workers], 3)})
        print(f"{task:10s} {length:4d} steps @ {image_size}px: rollout {inproc:8.3f} eps/s; collect (env + PNG + "
              f"MCAP, incl. env start-up) in-process {rates[0]:8.3f} eps/s, {workers} spawn workers "
              f"{rates[workers]:8.3f} eps/s", flush=True)
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m ddpwm.bench.data", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=40, help="Wall episodes (50 steps) in the loader dataset")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=2, help="DataLoader / collection workers")
    p.add_argument("--seconds", type=float, default=5.0, help="time per loader measurement")
    p.add_argument("--encoder", choices=["standin", "dinov2"], default="standin")
    p.add_argument("--tasks", nargs="*", default=list(TASKS), help="tasks for the collection benchmark")
    p.add_argument("--collect-episodes", type=int, default=4)
    p.add_argument("--collect-image-size", type=int, default=224)
    p.add_argument("--threads", type=int, default=2, help="torch threads (the target machine has 2 cores)")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        os.environ.setdefault("DDPWM_CACHE_DIR", str(tmp / "cache"))
        from ddpwm.data.collect import collect

        data = tmp / "wall"
        print(f"cpu cores visible: {os.cpu_count()}, torch threads: {torch.get_num_threads()}, load average "
          f"{os.getloadavg()[0]:.1f} (other processes share these cores)", flush=True)
        t0 = time.perf_counter()
        collect("wall", a.episodes, data, episode_length=50, env_kwargs={"image_size": 224}, shard_size=20,
                workers=a.workers, seed=0, progress=False)
        print(f"dataset: {a.episodes} Wall episodes x 51 frames at 224 px, collected in "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
        if a.encoder == "dinov2":
            from ddpwm.models.encoders import build_encoder

            encoder = build_encoder({"kind": "dinov2", "pretrained": False, "image_size": 196})
        else:
            encoder = PatchEmbedStandIn()
        loader_rows = bench_loader(data, encoder, a.workers, a.seconds, a.batch_size)
        collect_rows = bench_collection(a.tasks, a.collect_episodes, a.workers, a.collect_image_size, tmp)
    result = {"loader": loader_rows, "collection": collect_rows, "cpu_count": os.cpu_count(),
              "load_average_end": os.getloadavg()[0],
              "torch_threads": a.threads, "encoder": encoder.cache_key()}
    if a.out:
        a.out.write_text(json.dumps(result, indent=1))
    print(json.dumps({"windows_per_s": {f"{r['source']} w{r['num_workers']}": r["windows_per_s"]
                                        for r in loader_rows}}, indent=1))


if __name__ == "__main__":
    main()
