"""Picture grid of every task: ``python -m ddpwm.envs.gallery --out DIR``.

Creates each registered env that imports, runs its data policy from a seeded reset and writes
``DIR/<name>.png`` (one row of frames over time) and ``DIR/gallery.png`` (one row per env, labelled). Envs
whose module or dependencies are missing are skipped with a message; any other error is raised.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import gymnasium as gym
import numpy as np

from ddpwm.envs import ENV_IDS
from ddpwm.envs.render import image_grid, write_png


def rollout_frames(name: str, steps: int, frames: int, image_size: int, seed: int) -> list[np.ndarray]:
    """``frames`` pictures evenly spaced over a ``steps``-step data-policy rollout (first and last included)."""
    env = gym.make(ENV_IDS[name], image_size=image_size).unwrapped
    try:
        obs, _ = env.reset(seed=seed)
        policy = env.data_policy(np.random.default_rng(seed))
        keep = set(np.linspace(0, steps, frames).round().astype(int).tolist())
        out = [obs["visual"]] if 0 in keep else []
        for t in range(1, steps + 1):
            obs, *_ = env.step(policy(obs))
            if t in keep:
                out.append(obs["visual"])
        return out
    finally:
        env.close()


def label(img: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``img`` with ``text`` in its top-left corner (black on a white box)."""
    img = img.copy()
    scale = max(img.shape[0] / 400.0, 0.3)
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(img, (0, 0), (w + 6, h + base + 6), (255, 255, 255), -1)
    cv2.putText(img, text, (3, h + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def main(argv: list[str] | None = None) -> dict[str, str]:
    parser = argparse.ArgumentParser(description="Write a picture grid of every task's data-policy rollout.")
    parser.add_argument("--out", required=True, help="output folder (created if missing)")
    parser.add_argument("--envs", nargs="+", default=list(ENV_IDS), choices=list(ENV_IDS))
    parser.add_argument("--steps", type=int, default=50, help="env steps per rollout")
    parser.add_argument("--frames", type=int, default=6, help="pictures per env")
    parser.add_argument("--image-size", type=int, default=160)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.frames < 2:
        parser.error("--steps must be >= 1 and --frames >= 2")
    os.makedirs(args.out, exist_ok=True)

    rows, written, skipped = [], {}, {}
    for name in args.envs:
        t0 = time.perf_counter()
        try:
            frames = rollout_frames(name, args.steps, args.frames, args.image_size, args.seed)
        except (ImportError, gym.error.Error) as e:  # module or dependency missing, or the id not registered
            skipped[name] = f"{type(e).__name__}: {e}"
            print(f"gallery: skipped {name} ({skipped[name]})")
            continue
        path = os.path.join(args.out, f"{name}.png")
        write_png(path, image_grid([frames]))
        written[name] = path
        rows.append([label(frames[0], name)] + frames[1:])
        print(f"gallery: {name}: {len(frames)} frames over {args.steps} steps in {time.perf_counter() - t0:.1f} s "
              f"-> {path}")
    if not rows:
        raise SystemExit(f"gallery: no env could be created: {skipped}")
    path = os.path.join(args.out, "gallery.png")
    write_png(path, image_grid(rows))
    written["gallery"] = path
    print(f"gallery: {len(rows)} envs -> {path}")
    return written


if __name__ == "__main__":
    main()
