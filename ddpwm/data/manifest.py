"""``manifest.json``: the list of a dataset folder's shards, so a lost, truncated, altered or foreign shard is found
by name.

Written atomically by ``collect`` (after every finished shard) and ``ingest``; read by
:class:`~ddpwm.data.reader.TrajectoryDataset`, which checks every listed shard's size and sha256 (the sha256
through the digest records of :mod:`ddpwm.data.files`, so an unchanged shard is hashed once) and that no
unlisted ``*.mcap`` file is in the folder. Layout (``manifest_version`` 1)::

    {"manifest_version": 1,
     "dataset": {...},                  # the ddpwm.dataset record of the shards (without its checksum)
     "episodes": 5, "frames": 35,       # totals over the listed shards
     "planned_episodes": 6,             # optional: what the run that writes the folder will hold when finished
     "shards": [{"name": "shard_00000.mcap", "size": 123456, "sha256": "...", "episodes": [0, 1],
                 "frames": 14}, ...]}

``python -m ddpwm.data.manifest DIR`` verifies a dataset against its manifest and prints a report (exit status 1
on any problem; ``--full`` also reads every message of every shard). ``--write`` builds the manifest of a dataset
written before manifests existed, after reading every message of every shard.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ddpwm.data import format as fmt
from ddpwm.data.files import file_digests
from ddpwm.utils.io import atomic_write

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
SUPPORTED_MANIFEST_VERSIONS = (1,)
_SHA256 = re.compile(r"^[0-9a-f]{64}$")

#: what the user can do about a shard that is missing or damaged
REMEDY = ("restore it from a copy, or re-run the command that made the dataset with the same settings (collect and "
          "ingest resume: they re-create only missing or damaged shards), or pass strict=False (training: "
          "data.strict=false) to use the other shards")


def add_command(folder: Path) -> str:
    """The command that builds a manifest for ``folder``."""
    return f"python -m ddpwm.data.manifest {folder} --write"


def format_indices(indices: Sequence[int]) -> str:
    """``[4, 5, 7]`` -> ``"episodes 4-5, 7"``; ``[3]`` -> ``"episode 3"``."""
    ix = sorted(int(i) for i in indices)
    if not ix:
        return "no episodes"
    runs, start = [], ix[0]
    for a, b in zip(ix, ix[1:] + [None]):
        if b != a + 1:
            runs.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    return ("episode " if len(ix) == 1 else "episodes ") + ", ".join(runs)


# -- building and writing ---------------------------------------------------------------------------------------
def shard_entry(path: str | os.PathLike, episodes: Sequence[int], frames: int) -> dict[str, Any]:
    """The manifest entry of a finished shard: name, size, sha256 (hashing it, memoised), episodes, frames."""
    path = Path(path)
    return {"name": path.name, "size": path.stat().st_size, "sha256": file_digests(path).sha256,
            "episodes": [int(i) for i in episodes], "frames": int(frames)}


def new_manifest(dataset: dict[str, Any], planned_episodes: int | None = None) -> dict[str, Any]:
    """An empty manifest for shards of ``dataset`` (the ``ddpwm.dataset`` record)."""
    record = {k: v for k, v in dataset.items() if k != fmt.CHECKSUM_FIELD}
    out = {"manifest_version": MANIFEST_VERSION, "dataset": record, "episodes": 0, "frames": 0, "shards": []}
    if planned_episodes is not None:
        out["planned_episodes"] = int(planned_episodes)
    return out


def set_shard(manifest: dict[str, Any], entry: dict[str, Any]) -> None:
    """Add ``entry`` to ``manifest`` (replacing an entry of the same name) and update the totals."""
    shards = [s for s in manifest["shards"] if s["name"] != entry["name"]] + [entry]
    manifest["shards"] = sorted(shards, key=lambda s: s["name"])
    manifest["episodes"] = sum(len(s["episodes"]) for s in manifest["shards"])
    manifest["frames"] = sum(int(s["frames"]) for s in manifest["shards"])


def write_manifest(folder: str | os.PathLike, manifest: dict[str, Any]) -> Path:
    """Write ``folder/manifest.json`` atomically (readable like the shards, not private to the writer)."""
    path = Path(folder) / MANIFEST_NAME
    with atomic_write(path) as f:
        f.write(_dumps(manifest))
    return path


def _dumps(manifest: dict[str, Any]) -> str:
    """Indented JSON with one line per shard (a shard's episode list stays on its line)."""
    head = json.dumps({k: v for k, v in manifest.items() if k != "shards"}, indent=1)
    shards = ",\n".join("  " + json.dumps(s) for s in manifest["shards"])
    return head[:-2] + ',\n "shards": [' + (f"\n{shards}\n ]" if shards else "]") + "\n}\n"


# -- reading ------------------------------------------------------------------------------------------------------
def read_manifest(folder: str | os.PathLike) -> dict[str, Any] | None:
    """``folder``'s manifest, validated; None when the folder has none. An unreadable or malformed manifest raises
    :class:`~ddpwm.data.format.DatasetFormatError` naming the file and the field."""
    folder = Path(folder)
    path = folder / MANIFEST_NAME
    if not path.exists():
        return None
    fix = (f"restore it, or delete it and rebuild it from the shards with {add_command(folder)} (which checks "
           "every shard but cannot know which ones were lost)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise fmt.DatasetFormatError(f"{path}: not a readable JSON file ({e}); {fix}") from None

    def bad(where: str, value: Any, want: str):
        return fmt.DatasetFormatError(f"{path}: field {where} is {value!r}, expected {want}; {fix}")

    if not isinstance(data, dict):
        raise bad("(top level)", type(data).__name__, "a JSON object")
    version = data.get("manifest_version")
    if version not in SUPPORTED_MANIFEST_VERSIONS:
        raise fmt.DatasetFormatError(f"{path}: unknown manifest_version {version!r}; this ddpwm reads "
                                     f"{list(SUPPORTED_MANIFEST_VERSIONS)} (written by a newer ddpwm?)")
    if not isinstance(data.get("dataset"), dict):
        raise bad("dataset", data.get("dataset"), f"the {fmt.DATASET_RECORD} record (an object)")
    shards = data.get("shards")
    if not isinstance(shards, list):
        raise bad("shards", shards, "a list")
    names = set()
    for k, s in enumerate(shards):
        where = f"shards[{k}]"
        if not isinstance(s, dict):
            raise bad(where, s, "an object")
        name = s.get("name")
        if not isinstance(name, str) or not name.endswith(".mcap") or Path(name).name != name:
            raise bad(f"{where}.name", name, "a file name ending in .mcap")
        if name in names:
            raise bad(f"{where}.name", name, "a name listed once")
        names.add(name)
        for key in ("size", "frames"):
            if not isinstance(s.get(key), int) or isinstance(s.get(key), bool) or s[key] < 0:
                raise bad(f"{where}.{key}", s.get(key), "an integer >= 0")
        if not isinstance(s.get("sha256"), str) or not _SHA256.match(s["sha256"]):
            raise bad(f"{where}.sha256", s.get("sha256"), "64 lowercase hex digits")
        eps = s.get("episodes")
        if not isinstance(eps, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in eps):
            raise bad(f"{where}.episodes", eps, "a list of episode indices")
    total = sum(len(s["episodes"]) for s in shards)
    if data.get("episodes") != total:
        raise bad("episodes", data.get("episodes"), f"{total}, the number of episodes its shards list")
    return data


@dataclass
class ShardProblem:
    """A shard that does not match the manifest: ``kind`` is ``missing``, ``size``, ``sha256`` or ``unlisted``."""

    name: str
    kind: str
    message: str
    episodes: list[int] = field(default_factory=list)


def check_shard(path: Path, entry: dict[str, Any]) -> ShardProblem | None:
    """Compare one listed shard with its entry: present, same size (always checked), same sha256 (hashed only
    when the file changed since its last hash); None when it matches."""
    name, eps = entry["name"], format_indices(entry["episodes"])
    if not path.is_file():
        return ShardProblem(name, "missing", f"{name} is listed in {MANIFEST_NAME} but missing: the dataset has "
                                             f"lost {eps}; {REMEDY}", entry["episodes"])
    size = path.stat().st_size
    if size != entry["size"]:
        return ShardProblem(name, "size", f"{name} has {size} bytes but {MANIFEST_NAME} lists {entry['size']} "
                                          f"(truncated, or replaced by another file): {eps} cannot be trusted; "
                                          f"{REMEDY}", entry["episodes"])
    if file_digests(path).sha256 != entry["sha256"]:
        return ShardProblem(name, "sha256", f"{name} does not match its sha256 in {MANIFEST_NAME} (same size, "
                                            f"other bytes: altered or damaged since it was written): {eps} cannot "
                                            f"be trusted; {REMEDY}", entry["episodes"])
    return None


def check_shards(folder: Path, manifest: dict[str, Any], present: Sequence[Path]) -> list[ShardProblem]:
    """Every listed shard checked with :func:`check_shard`, plus every ``*.mcap`` in ``present`` that the
    manifest does not list."""
    problems = [p for s in manifest["shards"] if (p := check_shard(folder / s["name"], s)) is not None]
    listed = {s["name"] for s in manifest["shards"]}
    for shard in present:
        if shard.name not in listed:
            problems.append(ShardProblem(
                shard.name, "unlisted",
                f"{shard.name} is not listed in {MANIFEST_NAME}: it was added after the dataset was written (a "
                f"shard of another dataset or of another run?); move it out of {folder}, or, if it belongs here, "
                f"rebuild the manifest with {add_command(folder)} --force"))
    return sorted(problems, key=lambda p: p.name)


def incomplete_note(folder: Path, manifest: dict[str, Any]) -> str | None:
    """A warning text when the run writing the folder planned more episodes than its shards hold yet."""
    planned = manifest.get("planned_episodes")
    if isinstance(planned, int) and planned > manifest["episodes"]:
        return (f"{folder}: {manifest['episodes']} of the {planned} planned episodes are there: the run that writes "
                "this dataset was interrupted or is still running; re-run it with the same settings to finish it")
    return None


# -- the command line ----------------------------------------------------------------------------------------------
def _shard_dataset_problems(folder: Path, manifest: dict[str, Any], full: bool) -> dict[str, str]:
    """Per listed, byte-identical shard: what its own records say against the manifest (checksums, episodes)."""
    from ddpwm.data.reader import read_shard_index, verify_shard

    out = {}
    for s in manifest["shards"]:
        path = folder / s["name"]
        if not path.is_file():
            continue
        try:
            meta, refs = verify_shard(path) if full else read_shard_index(path)
        except fmt.DatasetFormatError as e:
            out[s["name"]] = str(e)
            continue
        diff = fmt.dataset_record_diff(meta, manifest["dataset"])
        if diff:
            out[s["name"]] = f"its {fmt.DATASET_RECORD} record differs from {MANIFEST_NAME}'s in fields {diff}"
        elif [r.index for r in refs] != s["episodes"] or sum(r.length for r in refs) != s["frames"]:
            out[s["name"]] = (f"holds {format_indices([r.index for r in refs])} ({sum(r.length for r in refs)} "
                              f"frames), {MANIFEST_NAME} lists {format_indices(s['episodes'])} ({s['frames']} frames)")
    return out


def verify(folder: str | os.PathLike, full: bool = False) -> tuple[bool, list[str]]:
    """Check a dataset folder against its manifest; returns (ok, report lines)."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    if manifest is None:
        return False, [f"{folder}: no {MANIFEST_NAME} (written before manifests existed?): build one with "
                       f"{add_command(folder)}"]
    present = sorted(folder.glob("*.mcap"))
    problems = {p.name: p.message for p in check_shards(folder, manifest, present)}
    for name, msg in _shard_dataset_problems(folder, manifest, full).items():
        problems.setdefault(name, f"{name}: {msg}")
    d = manifest["dataset"]
    lines = [f"{folder}: {d.get('env_id')}, {manifest['episodes']} episodes, {manifest['frames']} frames in "
             f"{len(manifest['shards'])} shards ({MANIFEST_NAME} version {manifest['manifest_version']}; "
             f"{'every message read' if full else 'sizes, sha256 and metadata checked'})"]
    for s in manifest["shards"]:
        state = "ok" if s["name"] not in problems else problems[s["name"]]
        lines.append(f"  {s['name']}  {format_indices(s['episodes'])}  {s['frames']} frames  {s['size']} bytes  "
                     f"{state}")
    lines += [f"  {name}  {msg}" for name, msg in problems.items() if name not in {s["name"] for s in
                                                                                    manifest["shards"]}]
    if (note := incomplete_note(folder, manifest)) is not None:
        lines.append(f"  note: {note}")
    lines.append("ok" if not problems else f"{len(problems)} shard(s) with problems")
    return not problems, lines


def build_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    """The manifest of the shards in ``folder`` after reading every message of every one; raises
    :class:`~ddpwm.data.format.DatasetFormatError` listing every shard that fails (nothing is written then)."""
    from ddpwm.data.reader import verify_shard

    folder = Path(folder)
    shards = sorted(folder.glob("*.mcap"))
    if not shards:
        raise FileNotFoundError(f"dataset folder {folder} holds no *.mcap shards")
    errors, manifest, seen = [], None, {}
    for shard in shards:
        try:
            meta, refs = verify_shard(shard)
        except fmt.DatasetFormatError as e:
            errors.append(str(e))
            continue
        if manifest is None:
            manifest = new_manifest(meta)
        elif diff := fmt.dataset_record_diff(meta, manifest["dataset"]):
            errors.append(f"{shard}: dataset record differs from the other shards' in fields {diff}")
            continue
        for r in refs:
            if r.index in seen:
                errors.append(f"{shard}: episode {r.index} also appears in {seen[r.index]}")
            seen[r.index] = shard.name
        set_shard(manifest, shard_entry(shard, [r.index for r in refs], sum(r.length for r in refs)))
    if errors:
        raise fmt.DatasetFormatError(f"{folder}: not writing {MANIFEST_NAME}, these shards fail:\n  "
                                     + "\n  ".join(errors))
    return manifest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ddpwm.data.manifest",
                                description="Verify a ddpwm dataset folder against its manifest.json, or build one.")
    p.add_argument("folder", type=Path)
    p.add_argument("--full", action="store_true", help="also read and check every message of every shard")
    p.add_argument("--write", action="store_true",
                   help="build manifest.json from the shards present, after reading every message of every shard")
    p.add_argument("--force", action="store_true",
                   help="with --write: replace an existing manifest.json that does not match the shards")
    a = p.parse_args(argv)
    if not a.folder.is_dir():
        print(f"dataset folder {a.folder} does not exist", file=sys.stderr)
        return 2
    if a.write:
        if (a.folder / MANIFEST_NAME).exists() and not a.force:
            try:
                ok, lines = verify(a.folder, full=True)
            except fmt.DatasetFormatError as e:
                ok, lines = False, [str(e)]
            if ok:
                print("\n".join(lines[:-1] + [f"{MANIFEST_NAME} already matches every shard: nothing to write"]))
                return 0
            print("\n".join(lines + [f"not replacing {a.folder / MANIFEST_NAME}: it disagrees with the shards, "
                                     "which may mean lost or altered data; if the shards present are meant to "
                                     "be the dataset, add --force"]))
            return 1
        try:
            manifest = build_manifest(a.folder)
        except (fmt.DatasetFormatError, FileNotFoundError) as e:
            print(str(e), file=sys.stderr)
            return 1
        path = write_manifest(a.folder, manifest)
        print(f"wrote {path}: {manifest['episodes']} episodes, {manifest['frames']} frames in "
              f"{len(manifest['shards'])} shards, every message checked")
        return 0
    try:
        ok, lines = verify(a.folder, full=a.full)
    except fmt.DatasetFormatError as e:
        print(str(e), file=sys.stderr)
        return 1
    print("\n".join(lines))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
