"""Fixtures of the data tests: hand-made episodes, a shard forger that follows the documented layout, a tiny encoder."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from ddpwm.data import Episode, dataset_record, write_shard
from ddpwm.data import format as fmt
from ddpwm.data.manifest import build_manifest, write_manifest


def make_episodes(n, lengths=None, size=16, action_dim=2, proprio_dim=2, state_dim=3, seed=0, start_index=0):
    """n random episodes; values are distinct per episode so mix-ups show."""
    rng = np.random.default_rng(seed)
    lengths = lengths or [8 + i for i in range(n)]
    eps = []
    for i, T in enumerate(lengths):
        eps.append(Episode(
            index=start_index + i,
            images=rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8),
            actions=rng.normal(size=(T - 1, action_dim)).astype(np.float32),
            proprio=rng.normal(size=(T, proprio_dim)).astype(np.float32),
            states=rng.normal(size=(T, state_dim)).astype(np.float32),
            seed=1000 + start_index + i,
        ))
    return eps


def make_meta(size=16, action_dim=2, proprio_dim=2, state_dim=3, frameskip=1):
    return dataset_record(env_id="test/Hand-v0", env_kwargs={"image_size": size}, image_size=size, frameskip=frameskip,
                          policy="hand", seed=0, action_dim=action_dim, proprio_dim=proprio_dim, state_dim=state_dim)


def forge_shard(path, meta, episodes, mutate=None, skip_topics=(), drop=(), seal=True):
    """Write a shard by hand from the documented layout (format.py), letting a test damage it:
    ``mutate(topic, episode_index, step, values) -> values`` edits vectors before encoding; ``drop`` lists
    (topic, episode_index, step) messages to leave out; ``seal=False`` leaves out the records' checksums (as
    format version 1 did)."""
    seal_ = fmt.seal_record if seal else dict
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile=fmt.PROFILE, library="forge")
        w.add_metadata(fmt.DATASET_RECORD, fmt.encode_record(seal_(meta)))
        ch = {}
        for topic in fmt.TOPICS:
            if topic in skip_topics:
                continue
            cls = fmt.CompressedImage if topic == fmt.CAMERA_TOPIC else fmt.Float32Array
            ch[topic] = w.register_channel(topic, "protobuf", register_schema(w, cls))
        clock, dt = 0, meta["dt_ns"]
        for ep in episodes:
            T = len(ep.images)
            for t in range(T):
                ts = clock + t * dt
                items = [(fmt.CAMERA_TOPIC, None), (fmt.PROPRIO_TOPIC, ep.proprio[t]), (fmt.STATE_TOPIC, ep.states[t])]
                if t < T - 1:
                    items.append((fmt.ACTION_TOPIC, ep.actions[t]))
                for topic, vals in items:
                    if topic not in ch or (topic, ep.index, t) in drop:
                        continue
                    if topic == fmt.CAMERA_TOPIC:
                        msg = fmt.encode_png(ep.images[t], ts)
                    else:
                        if mutate is not None:
                            vals = mutate(topic, ep.index, t, np.array(vals))
                        msg = fmt.encode_vector(vals, ep.index, t, ts)
                    w.add_message(ch[topic], log_time=ts, data=msg.SerializeToString(), publish_time=ts)
            w.flush()
            record = {"index": ep.index, "length": T, "start_time": clock, "end_time": clock + (T - 1) * dt,
                      "seed": ep.seed}
            w.add_metadata(fmt.EPISODE_RECORD, fmt.encode_record(seal_(record)))
            clock += (T + 1) * dt
        w.finish()


class TinyEncoder(torch.nn.Module):
    """A stand-in for the DINOv2 encoder with the contract's attributes: a patchify conv, (B, N, D) tokens."""

    def __init__(self, image_size=16, patch_size=4, embed_dim=8, seed=0, tag="v1"):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.image_size, self.patch_size, self.embed_dim = image_size, patch_size, embed_dim
        self.num_patches = (image_size // patch_size) ** 2
        self.name = "tiny"
        self.tag = tag
        self.proj = torch.nn.Conv2d(3, embed_dim, patch_size, patch_size)
        with torch.no_grad():
            self.proj.weight.copy_(torch.randn(self.proj.weight.shape, generator=g) * 0.1)
            self.proj.bias.zero_()
        self.calls = 0
        self.eval().requires_grad_(False)

    def cache_key(self):
        return f"tiny-{self.tag}-s{self.image_size}-p{self.patch_size}-d{self.embed_dim}"

    def forward(self, images):  # (B, 3, H, W) uint8|float -> (B, N, D)
        self.calls += 1
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        x = torch.nn.functional.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear")
        return self.proj(x).flatten(2).transpose(1, 2)


@pytest.fixture
def episodes():
    return make_episodes


@pytest.fixture
def meta():
    return make_meta


@pytest.fixture
def forge():
    return forge_shard


@pytest.fixture
def tiny_encoder():
    return TinyEncoder


def write_dataset(d, meta, episodes, shard_size=3, manifest=True):
    """Shards of ``shard_size`` episodes in folder ``d`` (and their manifest, as collect writes it)."""
    d.mkdir(parents=True, exist_ok=True)
    for k in range(0, len(episodes), shard_size):
        write_shard(d / f"shard_{k // shard_size:05d}.mcap", meta, episodes[k:k + shard_size])
    if manifest:
        write_manifest(d, build_manifest(d))
    return d


@pytest.fixture
def hand_dataset(tmp_path):
    """A two-shard dataset of 5 hand-made episodes, 16 px, with its manifest."""
    eps = make_episodes(5)
    m = make_meta()
    d = write_dataset(tmp_path / "hand", m, eps)
    return d, eps, m
