"""Reading the reference releases' torch files without running code from them.

DINO-WM saves whole modules and optimizers (``torch.save({"predictor": model, ...})``), so
``torch.load(weights_only=True)`` refuses its files, and ``weights_only=False`` would import the classes the file
names and call whatever the pickle asks for: a file can run any code. Here the pickle is read by an unpickler
whose every global goes through an allow-list, by ``module.name``:

- torch's tensor and parameter rebuild functions, ``collections.OrderedDict``, ``builtins.set`` / ``dict`` and a
  few value types (``torch.device``, ``torch.Size``, dtypes): what a tensor, a module's dicts and hooks tables
  need, and nothing that can reach other code;
- the module classes of the reference code and of ``torch.nn`` (``models.vit.ViTPredictor``,
  ``torch.nn.modules.linear.Linear`` ...): never imported; each becomes a :class:`Captured` record that only
  stores what the file holds for it (its ``__dict__``: parameters, buffers, sub-modules, plain attributes);
- objects that are dropped (the pickled optimizers and the ``accelerate`` state around them: anything under
  ``torch.optim.`` or ``accelerate.``): the same inert records, marked ``opaque``;
- ``collections.defaultdict`` becomes a plain dict (its factory is never called).

Any other global is refused with its name (:class:`RefusedGlobal`), before anything of it runs. Records are
built without calling any constructor of the file's choosing, so nothing in the file executes.
"""

from __future__ import annotations

import collections
import pickle
import zipfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import torch

from ddpwm.utils.io import UnsafeOrBadFile

#: what the unpickler hands out as the real thing: constructors of values, none of which can reach other code
_REAL = {
    "torch._utils._rebuild_tensor_v2": torch._utils._rebuild_tensor_v2,
    "torch._utils._rebuild_parameter": torch._utils._rebuild_parameter,
    "torch._utils._rebuild_parameter_with_state": getattr(torch._utils, "_rebuild_parameter_with_state", None),
    "collections.OrderedDict": collections.OrderedDict,
    "builtins.dict": dict,
    "builtins.set": set,
    "builtins.frozenset": frozenset,
    "torch.device": torch.device,
    "torch.Size": torch.Size,
}
_REAL.update({f"torch.{name}": getattr(torch, name) for name in (
    "float32", "float64", "float16", "bfloat16", "int64", "int32", "int16", "int8", "uint8", "bool")})
_REAL = {k: v for k, v in _REAL.items() if v is not None}

#: torch.nn module classes the references' modules are built from (read as records, never imported)
TORCH_MODULES = frozenset(f"torch.nn.modules.{n}" for n in (
    "container.ModuleList", "container.Sequential", "container.ModuleDict", "linear.Linear", "linear.Identity",
    "linear.NonDynamicallyQuantizableLinear", "normalization.LayerNorm", "activation.GELU", "activation.ReLU",
    "activation.SiLU", "activation.Softmax", "activation.MultiheadAttention", "dropout.Dropout", "conv.Conv1d",
    "conv.Conv2d", "conv.ConvTranspose2d",
))
#: namespaces whose objects are dropped (optimizer state and the accelerate objects pickled with it)
OPAQUE_PREFIXES = ("torch.optim.", "accelerate.", "torch.amp.grad_scaler.", "torch.cuda.amp.grad_scaler.")
_PY2_NAMES = {"__builtin__": "builtins", "copy_reg": "copyreg"}  # protocol-2 pickles name the builtins so


class RefusedGlobal(UnsafeOrBadFile):
    """A pickle names a global outside the allow-list; ``name`` is it (``module.name``)."""

    def __init__(self, message: str, name: str):
        super().__init__(message)
        self.name = name


class Captured:
    """What a pickle holds for an object of an allowed class, without that class: ``type_name``
    (``models.vit.ViTPredictor``), ``args`` (given to its constructor or ``__new__``), ``state`` (its
    ``__dict__``, from BUILD). ``opaque`` records are the dropped objects (optimizers)."""

    type_name: str = "?"
    opaque: bool = False

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.args, obj.state = args, {}
        return obj

    def __init__(self, *args, **kwargs):  # REDUCE calls the class: nothing to do
        pass

    def __setstate__(self, state):  # BUILD: store, never interpret
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots)
            state = {**(state[0] or {}), **(state[1] or {})}
        self.state = state if isinstance(state, dict) else {"__state__": state}

    def __repr__(self) -> str:
        return f"<captured {self.type_name}>"

    # ---- modules ---------------------------------------------------------------------------------------------
    @property
    def short(self) -> str:
        return self.type_name.rsplit(".", 1)[-1]

    def children(self) -> dict[str, "Captured"]:
        mods = self.state.get("_modules") or {}
        return {k: v for k, v in mods.items() if v is not None}

    def child(self, *path: str) -> "Captured":
        node = self
        for p in path:
            kids = node.children()
            if p not in kids:
                raise KeyError(f"{node.type_name} has no sub-module {p!r} (has {list(kids)})")
            node = kids[p]
        return node

    def attr(self, name: str, default: Any = ...) -> Any:
        if name in self.state:
            return self.state[name]
        if default is ...:
            raise KeyError(f"{self.type_name} has no attribute {name!r}")
        return default

    def state_dict(self, prefix: str = "") -> dict[str, torch.Tensor]:
        """Parameters and persistent buffers under their ``state_dict`` names, as the module would give them."""
        out: dict[str, torch.Tensor] = {}
        for name, p in (self.state.get("_parameters") or {}).items():
            if p is not None:
                out[prefix + name] = p.detach()
        skip = set(self.state.get("_non_persistent_buffers_set") or ())
        for name, b in (self.state.get("_buffers") or {}).items():
            if b is not None and name not in skip:
                out[prefix + name] = b.detach()
        for name, m in self.children().items():
            out.update(m.state_dict(f"{prefix}{name}."))
        return out

    def walk(self, prefix: str = "") -> Iterator[tuple[str, "Captured"]]:
        yield prefix.rstrip("."), self
        for name, m in self.children().items():
            yield from m.walk(f"{prefix}{name}.")


class _PlainDefaultDict(dict):
    """``collections.defaultdict`` read as a plain dict: the pickled factory is kept, never called."""

    def __init__(self, factory=None, *args):
        super().__init__(*args)
        self.factory = factory

    def __reduce__(self):  # pragma: no cover - never pickled again
        return dict, (dict(self),)


def _latin1(s: str, encoding: str = "latin1") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for bytes, for the latin-1 codec only."""
    if encoding not in ("latin1", "latin-1"):
        raise RefusedGlobal(f"_codecs.encode with encoding {encoding!r} is not allowed", "_codecs.encode")
    return s.encode("latin1")


def make_unpickler(allowed_classes: Iterable[str], path: Path, what: str):
    """An ``Unpickler`` class whose ``find_class`` admits ``allowed_classes`` (as records), torch.nn modules
    (records), the opaque namespaces (opaque records), the value constructors in ``_REAL``; nothing else."""
    allowed = frozenset(allowed_classes) | TORCH_MODULES
    records: dict[str, type] = {}

    def record_type(name: str, opaque: bool) -> type:
        if name not in records:
            records[name] = type(name.rsplit(".", 1)[-1], (Captured,), {"type_name": name, "opaque": opaque})
        return records[name]

    class RestrictedUnpickler(pickle.Unpickler):
        def find_class(self, module: str, name: str):
            module = _PY2_NAMES.get(module, module)
            full = f"{module}.{name}"
            if full in _REAL:
                return _REAL[full]
            if full == "collections.defaultdict":
                return _PlainDefaultDict
            if full == "_codecs.encode":
                return _latin1
            if full in allowed:
                return record_type(full, opaque=False)
            if full.startswith(OPAQUE_PREFIXES):
                return record_type(full, opaque=True)
            raise RefusedGlobal(
                f"{what} {path} was refused: its pickle names {full!r}, which is not on the allow-list of"
                f" {what} files. Nothing of it was run. If the file is yours and you trust it, re-save it as plain"
                f" state dicts (docs/interop.md, 'Converting a file by hand')", full)

    return RestrictedUnpickler


def load_reference_file(path: str | Path, allowed_classes: Iterable[str], what: str = "reference checkpoint") -> Any:
    """Read a torch file of a reference release: plain tensors/dicts with ``weights_only=True``; a pickle of
    modules through the restricted unpickler (records instead of the classes); anything else refused.

    Raises :class:`UnsafeOrBadFile` (missing, unreadable) or :class:`RefusedGlobal` (a global off the list).
    """
    path = Path(path)
    if not path.is_file():
        raise UnsafeOrBadFile(f"{what} {path} does not exist" + (" (it is a folder)" if path.is_dir() else ""))
    if not zipfile.is_zipfile(path):
        raise UnsafeOrBadFile(
            f"{what} {path} is not a zip-format torch file (torch.save since torch 1.6); the legacy format is not"
            f" read here. Re-save it with a current torch from the code that made it (docs/interop.md)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - refused or unreadable: try the restricted reader, which names the problem
        pass
    module = _PickleModule(make_unpickler(allowed_classes, path, what))
    try:
        return torch.load(path, map_location="cpu", weights_only=False, pickle_module=module)
    except RefusedGlobal:
        raise
    except Exception as e:  # noqa: BLE001
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise UnsafeOrBadFile(f"{what} {path} is not a readable torch file: {type(e).__name__}: {first}") from None


class _PickleModule:
    """What ``torch.load(pickle_module=...)`` uses of a pickle module: ``Unpickler``, ``load`` and ``__name__``."""

    __name__ = "ddpwm.interop.safe_load"

    def __init__(self, unpickler: type):
        self.Unpickler = unpickler

    def load(self, f, **kwargs):  # legacy format only, refused above
        return self.Unpickler(f, **kwargs).load()


def captured_types(obj: Any) -> list[str]:
    """Every record type name in a loaded object tree (for messages and tests)."""
    seen: set[str] = set()

    def visit(o, depth=0):
        if depth > 50:
            return
        if isinstance(o, Captured):
            seen.add(o.type_name)
            for v in o.state.values():
                visit(v, depth + 1)
        elif isinstance(o, Mapping):
            for v in o.values():
                visit(v, depth + 1)
        elif isinstance(o, (list, tuple)):
            for v in o:
                visit(v, depth + 1)

    visit(obj)
    return sorted(seen)
