"""Convert the datasets DINO-WM released into the ddpwm MCAP layout.

``python -m ddpwm.data.ingest --format pusht|pointmaze|wall|deformable SRC DST``

Source layouts (as DINO-WM's loaders read them):

- ``pusht`` (``pusht_noise/{train,val}``): ``states.pth`` (N, T, 5) agent xy, block xy, angle (or 7 with the
  velocity), ``rel_actions.pth`` (N, T, 2) in pixels, ``velocities.pth`` (N, T, 2), ``seq_lengths.pkl``,
  ``obses/episode_XXX.mp4``. Actions are divided by 100 (DINO-WM's ``action_scale``: the env moves the target
  by ``100 * a``); state = (agent xy, block xy, angle, agent v), proprio = (agent xy, agent v). A SRC holding
  ``train/`` and ``val/`` gives ``DST/train`` and ``DST/val``.
- ``pointmaze``: ``states.pth`` (N, T, 4) qpos + qvel, ``actions.pth`` (N, T, 2), ``seq_lengths.pth``,
  ``obses/episode_XXX.pth`` (T, H, W, 3) uint8; proprio = state.
- ``wall`` (``wall_single``): ``states.pth`` (N, T, 2), ``actions.pth``, optional ``seq_lengths.pth`` (else
  every episode has T frames), optional ``wall_locations.pth`` / ``door_locations.pth`` (N, T, 1), obses as
  PointMaze; proprio = dot xy, state = (x, y, wall_x, door_y) as our Wall env when the locations are there.
- ``deformable`` (``deformable/{rope,granular}``): ``states.pth`` (N, T, P, 4) particles, ``actions.pth``
  (N, T, 4), ``NNNNNN/obses.pth`` (T, H, W, 3); state = particles flattened (P * 4, FleX layout), proprio =
  the pusher's xy at the end of the last push ((0, 0) before the first), as our MPM envs.

DINO-WM stores one action per frame; action t leads from frame t to t+1, so the action of an episode's last
frame (which leads nowhere recorded) is dropped. Float images in [0, 1] become uint8; ``--image-size`` resizes
with INTER_AREA. Shards are written atomically and listed in ``manifest.json`` (:mod:`ddpwm.data.manifest`) as
they are finished; a rerun keeps the shards already converted that check out in full and converts the rest
(a damaged one is moved aside to ``<name>.corrupt`` and converted again, :mod:`ddpwm.data.resume`).
"""

from __future__ import annotations

import argparse
import io
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from ddpwm.data import manifest as mf
from ddpwm.data.format import DEFAULT_DT_NS, Episode
from ddpwm.data.resume import check_existing_shard, read_manifest_for_resume, remove_stale_temp_files
from ddpwm.data.writer import ShardWriter, dataset_record

#: format -> (env id, DINO-WM frameskip); deformable picks rope or granular with --env
FORMATS = {
    "pusht": ("ddpwm/PushT-v0", 5),
    "pointmaze": ("ddpwm/PointMaze-v0", 5),
    "wall": ("ddpwm/Wall-v0", 5),
    "deformable": (None, 1),
}
DEFORMABLE_ENVS = {"rope": "ddpwm/Rope-v0", "granular": "ddpwm/Granular-v0"}
PUSHT_ACTION_SCALE = 100.0


class _ListUnpickler(pickle.Unpickler):
    """``seq_lengths.pkl`` is a list of ints (or a NumPy array): refuse any other global than NumPy's array
    reconstruction, so a hostile pickle cannot run code."""

    ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
               ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "scalar"),
               ("numpy._core.multiarray", "scalar")}

    def find_class(self, module, name):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"seq_lengths.pkl: refusing to load {module}.{name}")


def _load_tensor(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"missing {path}")
    try:
        t = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{path}: not a readable torch tensor file: {e}") from None
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{path}: expected a tensor, got {type(t).__name__}")
    return t.numpy() if t.dtype != torch.bfloat16 else t.float().numpy()


def _load_lengths(path: Path, n: int, default: int | None) -> np.ndarray:
    if not path.exists():
        if default is None:
            raise FileNotFoundError(f"missing {path}")
        return np.full(n, default, np.int64)
    if path.suffix == ".pkl":
        with open(path, "rb") as f:
            raw = _ListUnpickler(io.BytesIO(f.read())).load()
        lengths = np.asarray(raw, np.int64).reshape(-1)
    else:
        lengths = _load_tensor(path).astype(np.int64).reshape(-1)
    if len(lengths) != n:
        raise ValueError(f"{path}: {len(lengths)} lengths for {n} episodes in states.pth")
    return lengths


def _to_uint8_thwc(frames: np.ndarray, where: str) -> np.ndarray:
    if frames.ndim != 4:
        raise ValueError(f"{where}: expected (T, H, W, 3) frames, got shape {frames.shape}")
    if frames.shape[-1] != 3 and frames.shape[1] == 3:
        frames = frames.transpose(0, 2, 3, 1)  # TCHW -> THWC
    if frames.shape[-1] != 3:
        raise ValueError(f"{where}: expected RGB frames (T, H, W, 3), got shape {frames.shape}")
    if frames.dtype != np.uint8:
        f = frames.astype(np.float32)
        frames = np.clip(np.rint(f * 255.0 if f.max() <= 1.0 else f), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frames)


def read_mp4(path: Path) -> np.ndarray:
    """All frames of a video as (T, H, W, 3) RGB uint8 (OpenCV ``VideoCapture``)."""
    if not path.is_file():
        raise FileNotFoundError(f"missing {path}")
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame[..., ::-1])
    finally:
        cap.release()
    if not frames:
        raise ValueError(f"{path}: no decodable video frames")
    return np.stack(frames)


def _resize(frames: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def _actions_for(actions: np.ndarray, T: int, where: str) -> np.ndarray:
    """The T-1 actions leading between the T frames (DINO-WM has one per frame: the last one is dropped)."""
    if len(actions) < T - 1:
        raise ValueError(f"{where}: {len(actions)} actions for {T} frames")
    return actions[: T - 1]


class Source:
    """One DINO-WM folder: ``count``, ``dims`` and ``episode(i) -> (frames, actions, proprio, states)``."""

    def __init__(self, fmt_name: str, src: Path):
        self.fmt, self.src = fmt_name, src
        load = {"pusht": self._load_pusht, "pointmaze": self._load_maze, "wall": self._load_wall,
                "deformable": self._load_deformable}[fmt_name]
        load()
        if np.any(self.lengths < 1) or np.any(self.lengths > self.max_len):
            raise ValueError(f"{src}: episode lengths must be in [1, {self.max_len}], got "
                             f"{self.lengths.min()}..{self.lengths.max()}")

    # -- loaders: each sets states, actions, proprio (N, T_max, .) arrays, lengths and a frame reader ------
    def _load_pusht(self):
        s = self.src
        states = _load_tensor(s / "states.pth").astype(np.float32)
        vel = _load_tensor(s / "velocities.pth").astype(np.float32)
        self.actions = _load_tensor(s / "rel_actions.pth").astype(np.float32) / PUSHT_ACTION_SCALE
        if states.shape[-1] == 5:
            states = np.concatenate([states, vel], -1)
        if states.shape[-1] != 7:
            raise ValueError(f"{s / 'states.pth'}: expected 5 (or 7) values per frame, got {states.shape[-1]}")
        self.states, self.proprio = states, np.concatenate([states[..., :2], vel], -1)
        self.lengths = _load_lengths(s / "seq_lengths.pkl", len(states), None)
        self.frames = lambda i: read_mp4(s / "obses" / f"episode_{i:03d}.mp4")

    def _load_maze(self):
        s = self.src
        self.states = _load_tensor(s / "states.pth").astype(np.float32)
        self.actions = _load_tensor(s / "actions.pth").astype(np.float32)
        self.proprio = self.states
        self.lengths = _load_lengths(s / "seq_lengths.pth", len(self.states), None)
        self.frames = lambda i: _load_tensor(s / "obses" / f"episode_{i:03d}.pth")

    def _load_wall(self):
        s = self.src
        pos = _load_tensor(s / "states.pth").astype(np.float32)
        self.actions = _load_tensor(s / "actions.pth").astype(np.float32)
        self.proprio = pos
        self.states = pos
        if (s / "wall_locations.pth").exists() and (s / "door_locations.pth").exists():
            wall = _load_tensor(s / "wall_locations.pth").astype(np.float32).reshape(*pos.shape[:2], -1)[..., :1]
            door = _load_tensor(s / "door_locations.pth").astype(np.float32).reshape(*pos.shape[:2], -1)[..., :1]
            self.states = np.concatenate([pos, wall, door], -1)
        self.lengths = _load_lengths(s / "seq_lengths.pth", len(pos), pos.shape[1])
        self.frames = lambda i: _load_tensor(s / "obses" / f"episode_{i:03d}.pth")

    def _load_deformable(self):
        s = self.src
        parts = _load_tensor(s / "states.pth").astype(np.float32)
        if parts.ndim != 4:
            raise ValueError(f"{s / 'states.pth'}: expected (N, T, P, D) particles, got shape {parts.shape}")
        self.states = parts.reshape(*parts.shape[:2], -1)
        self.actions = _load_tensor(s / "actions.pth").astype(np.float32)
        if self.actions.shape[-1] != 4:
            raise ValueError(f"{s / 'actions.pth'}: expected 4 values per push, got {self.actions.shape[-1]}")
        ends = self.actions[..., 2:4]  # pusher end point of push t = the proprio of frame t+1
        T = parts.shape[1]
        prev = np.concatenate([np.zeros_like(ends[:, :1]), ends], 1)[:, :T]
        if prev.shape[1] < T:
            prev = np.concatenate([prev, np.repeat(prev[:, -1:], T - prev.shape[1], 1)], 1)
        self.proprio = prev
        self.lengths = np.full(len(parts), T, np.int64)
        self.frames = lambda i: _load_tensor(s / f"{i:06d}" / "obses.pth")

    @property
    def count(self) -> int:
        return len(self.states)

    @property
    def max_len(self) -> int:
        return self.states.shape[1]

    def episode(self, i: int, image_size: int | None) -> Episode:
        T = int(self.lengths[i])
        where = f"{self.src} episode {i}"
        frames = _to_uint8_thwc(np.asarray(self.frames(i)), where)
        if len(frames) < T:
            raise ValueError(f"{where}: {len(frames)} frames, seq_length {T}")
        for name in ("actions", "proprio", "states"):
            v = getattr(self, name)[i]
            if not np.all(np.isfinite(v[:T])):
                raise ValueError(f"{where}: NaN or inf in {name}")
        return Episode(index=i, images=_resize(frames[:T], image_size),
                       actions=_actions_for(self.actions[i], T, where), proprio=self.proprio[i, :T],
                       states=self.states[i, :T], seed=None)


def ingest(fmt_name: str, src: str | Path, dst: str | Path, env: str | None = None, image_size: int | None = None,
           shard_size: int = 100, progress: bool = True) -> list[Path]:
    """Convert one DINO-WM dataset folder (or its ``train``/``val`` pair) into ddpwm shards; returns the
    dataset folders written."""
    src, dst = Path(src), Path(dst)
    if fmt_name not in FORMATS:
        raise ValueError(f"--format {fmt_name!r}: expected one of {sorted(FORMATS)}")
    if not src.is_dir():
        raise FileNotFoundError(f"source folder {src} does not exist")
    splits = [n for n in ("train", "val") if (src / n / "states.pth").exists()]
    if splits and not (src / "states.pth").exists():
        return [_ingest_one(fmt_name, src / n, dst / n, env, image_size, shard_size, progress)[0] for n in splits]
    return [_ingest_one(fmt_name, src, dst, env, image_size, shard_size, progress)[0]]


def _ingest_one(fmt_name, src: Path, dst: Path, env, image_size, shard_size, progress):
    env_id, frameskip = FORMATS[fmt_name]
    if fmt_name == "deformable":
        name = env or src.name
        if name not in DEFORMABLE_ENVS:
            raise ValueError(f"deformable {src}: pass --env rope|granular (the folder is named {src.name!r})")
        env_id = DEFORMABLE_ENVS[name]
    source = Source(fmt_name, src)
    first = source.episode(0, image_size)
    size = first.images.shape[1]
    if first.images.shape[1] != first.images.shape[2]:
        raise ValueError(f"{src}: frames are {first.images.shape[1:3]}, square frames expected (use --image-size)")
    meta = dataset_record(
        env_id=env_id, env_kwargs={"image_size": size}, image_size=size, frameskip=frameskip,
        policy=f"dino_wm:{fmt_name}", seed=None, action_dim=source.actions.shape[-1],
        proprio_dim=source.proprio.shape[-1], state_dim=source.states.shape[-1], dt_ns=DEFAULT_DT_NS,
        source=f"ddpwm.data.ingest --format {fmt_name} {src.resolve()}",
    )
    dst.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(dst)
    n_shards = math.ceil(source.count / shard_size)
    old = read_manifest_for_resume(dst)
    listed = {} if old is None else {s["name"]: s for s in old["shards"]}
    manifest = mf.new_manifest(meta, planned_episodes=source.count)
    bar = tqdm(total=source.count, desc=f"ingesting {src}", unit="ep", disable=not progress)
    for k in range(n_shards):
        indices = list(range(k * shard_size, min((k + 1) * shard_size, source.count)))
        path = dst / f"shard_{k:05d}.mcap"
        entry = check_existing_shard(path, meta, indices, listed.get(path.name)) if path.exists() else None
        if entry is None:
            with ShardWriter(path, meta) as w:
                for i in indices:
                    w.add_episode(first if i == 0 else source.episode(i, image_size))
            entry = mf.shard_entry(path, indices, w.frames)
        mf.set_shard(manifest, entry)
        mf.write_manifest(dst, manifest)
        bar.update(len(indices))
    bar.close()
    return dst, meta


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m ddpwm.data.ingest", description=__doc__.split("\n\n")[0])
    p.add_argument("--format", required=True, choices=sorted(FORMATS))
    p.add_argument("--env", choices=sorted(DEFORMABLE_ENVS), help="deformable only: rope or granular")
    p.add_argument("--image-size", type=int, default=None, help="resize frames to S x S (INTER_AREA)")
    p.add_argument("--shard-size", type=int, default=100, help="episodes per MCAP shard")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path)
    a = p.parse_args(argv)
    for d in ingest(a.format, a.src, a.dst, env=a.env, image_size=a.image_size, shard_size=a.shard_size,
                    progress=not a.no_progress):
        print(d)


if __name__ == "__main__":
    main()
