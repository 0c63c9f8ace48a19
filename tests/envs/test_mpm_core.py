"""MPM core: the Taichi runtime helper, config checks, fused vs per-substep launches, blow-up detection."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

from ddpwm.envs.mpm import (
    MaterialConfig,
    MPMConfig,
    MPMSimulator,
    PusherConfig,
    SimulationError,
    check_process,
    ti_init,
)


@pytest.fixture(scope="module", autouse=True)
def taichi_runtime(request):
    """One deterministic CPU runtime; its kernel cache lives in pytest's cache folder (kept between runs)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(request.config.cache.mkdir("ddpwm")))
        yield ti_init("cpu", deterministic=True)


def block_config(**kw) -> MPMConfig:
    """A small elastic block (6 x 4 particles) on a 32^2 grid: cheap to compile and run."""
    return MPMConfig(n_particles=24, particle_volume=0.6 * 0.4 / 24, n_grid=32, deterministic=True, **kw)


def block_positions() -> np.ndarray:
    xs, ys = (np.arange(6) + 0.5) / 6 * 0.6 - 0.3, (np.arange(4) + 0.5) / 4 * 0.4 - 0.2
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)


def test_ti_init_is_idempotent_and_refuses_a_different_backend(taichi_runtime):
    assert ti_init("cpu", deterministic=True) is taichi_runtime
    assert ti_init("cpu") is taichi_runtime  # a later request keeps the first call's settings
    assert taichi_runtime.is_cpu
    assert os.path.basename(taichi_runtime.cache_dir) == "taichi" and os.path.isdir(taichi_runtime.cache_dir)
    with pytest.raises(RuntimeError, match="cannot switch"):
        ti_init("cuda")
    with pytest.raises(ValueError, match="arch must be one of"):
        ti_init("tpu")
    if taichi_runtime.num_threads != 1:  # some earlier test module initialised taichi multi-threaded
        with pytest.raises(ValueError, match="one-thread"):
            MPMSimulator(block_config(fuse_substeps=False))


def test_auto_backend_starts_quietly_in_a_fresh_process(tmp_path):
    """'auto' picks CUDA, Vulkan or the CPU without crashing (probing OpenGL segfaults without a GPU driver)."""
    code = "from ddpwm.envs.mpm import ti_init; s = ti_init('auto'); print('ARCH', s.arch)"
    env = {**os.environ, "DDPWM_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ARCH ") and out.stdout.split()[1] in ("x64", "arm64", "cuda", "vulkan")
    assert "[Taichi]" not in out.stdout + out.stderr  # no banner, no version-check chatter


def test_a_forked_child_is_told_to_use_spawn():
    pid = os.fork()
    if pid == 0:  # child: must refuse to touch taichi
        try:
            check_process()
        except RuntimeError as err:
            os._exit(3 if "spawn" in str(err) else 4)
        os._exit(0)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 3
    check_process()  # the parent itself is fine


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"material": MaterialConfig(kind="jelly")}, "material.kind"),
        ({"material": MaterialConfig(kind="sand", max_packing=0.5)}, "max_packing"),
        ({"pusher": PusherConfig(shape="sphere")}, "pusher.shape"),
        ({"n_grid": 8}, "n_grid"),
    ],
)
def test_bad_config_raises(kw, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(block_config(), **kw)


def test_fused_substeps_match_one_launch_per_substep():
    runs = []
    for fused in (True, False):  # the per-substep launches are the GPU path, run here on the CPU
        sim = MPMSimulator(dataclasses.replace(block_config(fuse_substeps=fused), deterministic=False))
        assert sim.fused is fused
        sim.set_positions(block_positions())
        sim.push(np.array([-0.8, 0.0]), np.array([0.1, 0.05]))
        runs.append(sim.positions())
    assert np.abs(runs[0] - block_positions()).max() > 0.1  # the push moved the block
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-5)


def test_set_positions_checks_shape_and_domain():
    sim = MPMSimulator(block_config())
    with pytest.raises(ValueError, match="shape"):
        sim.set_positions(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="inside"):
        sim.set_positions(block_positions() + [3.4, 0.0])


def test_an_unstable_time_step_raises_instead_of_returning_garbage():
    sim = MPMSimulator(dataclasses.replace(block_config(), cfl=40.0))  # dt far beyond the stable limit
    sim.set_positions(block_positions())
    with pytest.raises(SimulationError, match="phase"):
        for _ in range(3):
            sim.push(np.array([-0.8, 0.0]), np.array([0.2, 0.0]))


def test_closed_simulators_free_their_fields_and_refuse_work():
    for _ in range(3):  # build and free a few: each lives in its own taichi SNode tree
        sim = MPMSimulator(block_config())
        sim.set_positions(block_positions())
        sim.close()
        sim.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        sim.push(np.zeros(2), np.ones(2))
