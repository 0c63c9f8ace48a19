"""The configs ship inside the package: the library and the entry points read them from ``ddpwm.conf`` only."""

import fnmatch
import tomllib
from pathlib import Path

import ddpwm
from ddpwm.conf import config_dir

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_config_dir_is_inside_the_package():
    conf, package = config_dir(), Path(ddpwm.__file__).resolve().parent
    assert conf.is_relative_to(package) and conf.name == "conf"
    for name in ("train", "pretrain", "plan", "collect", "landscape"):
        assert (conf / f"{name}.yaml").is_file(), name
    assert not (REPO_ROOT / "conf").exists(), "a second config folder at the repository root"


def test_package_data_globs_cover_every_config():
    pyproject = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    setuptools = pyproject["tool"]["setuptools"]
    assert any(fnmatch.fnmatch("ddpwm.conf", p) for p in setuptools["packages"]["find"]["include"])
    globs = setuptools["package-data"]["ddpwm.conf"]
    conf = config_dir()
    shipped = {p for g in globs for p in conf.glob(g) if p.is_file()}
    configs = set(conf.rglob("*.yaml"))
    assert configs and configs <= shipped, sorted(str(p.relative_to(conf)) for p in configs - shipped)
