"""Reference files are read without running anything from them: a hostile pickle in the DINO-WM format is refused
by name and its payload never executes (the marker file is not created)."""

import os
import pickle
import zipfile

import pytest
import torch
from conftest import DINO_ENCODER

from ddpwm.interop import ImportRefused, RefusedGlobal, import_checkpoint, load_reference_file
from ddpwm.interop.dino_wm import DINO_WM_CLASSES
from ddpwm.utils.io import UnsafeOrBadFile


class _Payload:
    """Pickles as a call of ``fn(*args)``: what a malicious checkpoint does."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


def _module_named(module: str, name: str):
    """A class that pickles under ``module.name`` (as DINO-WM's classes do), here to carry a hostile state."""
    cls = type(name, (), {})
    cls.__module__, cls.__qualname__ = module, name
    return cls


def _saved_as(cls, obj, path):
    """torch.save ``obj`` while ``cls`` is importable under its module name (pickle checks that), then remove it."""
    import sys
    import types

    created = cls.__module__ not in sys.modules
    mod = sys.modules.setdefault(cls.__module__, types.ModuleType(cls.__module__))
    setattr(mod, cls.__qualname__, cls)
    try:
        torch.save(obj, path)
    finally:
        delattr(mod, cls.__qualname__)
        if created:
            del sys.modules[cls.__module__]


def _hostile_files(tmp_path, marker):
    cmd = f"touch {marker}"
    files = {}
    # 1. the payload in place of the predictor of a DINO-WM checkpoint dict
    p = tmp_path / "system.pth"
    torch.save({"epoch": 1, "predictor": _Payload(os.system, cmd)}, p)
    files["posix.system"] = p
    # 2. hidden in the state of an allowed DINO-WM module class
    vit = _module_named("models.vit", "ViTPredictor")
    obj = vit()
    obj.__dict__ = {"_modules": {"transformer": _Payload(exec, f"import os; os.system({cmd!r})")},
                    "pos_embedding": torch.zeros(1, 2, 3)}
    p = tmp_path / "nested.pth"
    _saved_as(vit, {"epoch": 1, "predictor": obj}, p)
    files["builtins.exec"] = p
    # 3. a name beside the allowed ones, under an allowed module
    evil = _module_named("models.vit", "system")
    p = tmp_path / "lookalike.pth"
    _saved_as(evil, {"predictor": _Payload(evil, cmd)}, p)
    files["models.vit.system"] = p
    # 4. a builtin that reaches everything
    p = tmp_path / "getattr.pth"
    torch.save({"predictor": _Payload(getattr, "x", "upper")}, p)
    files["builtins.getattr"] = p
    # 5. the same with a plain pickle (protocol 2) written into a torch zip by hand
    p = tmp_path / "handmade.pth"
    torch.save({"predictor": torch.zeros(1)}, p)
    with zipfile.ZipFile(p) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    name = next(n for n in entries if n.endswith("data.pkl"))
    entries[name] = pickle.dumps({"predictor": _Payload(eval, f"__import__('os').system({cmd!r})")}, protocol=2)
    with zipfile.ZipFile(p, "w") as z:
        for n, data in entries.items():
            z.writestr(n, data)
    files["builtins.eval"] = p
    return files


def test_hostile_pickles_are_refused_without_running(tmp_path):
    marker = tmp_path / "PWNED"
    for refused, path in _hostile_files(tmp_path, marker).items():
        with pytest.raises(RefusedGlobal) as e:
            load_reference_file(path, DINO_WM_CLASSES, what="DINO-WM checkpoint")
        assert e.value.name == refused and refused in str(e.value) and "Nothing of it was run" in str(e.value)
        with pytest.raises((RefusedGlobal, ImportRefused)):  # the command refuses it the same way
            import_checkpoint("dino_wm", path, tmp_path / "out.ckpt", env="wall", encoder=DINO_ENCODER)
        assert not marker.exists(), f"{path.name}: the payload ran"
    assert not (tmp_path / "out.ckpt").exists()


def test_the_payload_would_run_with_an_unrestricted_load(tmp_path):
    """The files are really hostile: torch.load(weights_only=False) runs them (the control of the test above)."""
    marker = tmp_path / "PWNED"
    path = _hostile_files(tmp_path, marker)["posix.system"]
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_other_formats_and_plain_files(tmp_path):
    legacy = tmp_path / "legacy.pth"
    with open(legacy, "wb") as f:
        pickle.dump({"predictor": _Payload(os.system, "true")}, f)
    with pytest.raises(UnsafeOrBadFile, match="not a zip-format torch file"):
        load_reference_file(legacy, DINO_WM_CLASSES)
    with pytest.raises(UnsafeOrBadFile, match="does not exist"):
        load_reference_file(tmp_path / "missing.pth", DINO_WM_CLASSES)
    plain = tmp_path / "plain.pth"
    torch.save({"predictor": {"w": torch.ones(2)}}, plain)  # plain tensors: read with weights_only=True
    assert torch.equal(load_reference_file(plain, ())["predictor"]["w"], torch.ones(2))
