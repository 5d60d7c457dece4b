"""Nothing foreign run (issue 21): a study imports only code beside it, and a policy zip's pickles never run."""
from __future__ import annotations

import base64
import contextlib
import json
import os
import pickle
import warnings
import zipfile
from pathlib import Path

import pytest

import hocbf
from hocbf import ConfigError
from hocbf.study import load_study

from test_schema import PLUGINS, point_study

#: a module that leaves a mark when it runs
MARKER = "import pathlib\npathlib.Path({path!r}).write_text('ran')\n"


@pytest.fixture
def study_dir(tmp_path, monkeypatch):
    folder = tmp_path / "study"
    folder.mkdir()
    monkeypatch.chdir(tmp_path)
    yield folder
    for group, name in (("systems", "test-point"), ("controllers", "test-to-goal")):
        if name in hocbf.plugins(group):
            hocbf.registry.unregister(group, name)


@pytest.mark.parametrize("entry", ["../evil.py", "../evil", "/ABS/evil.py", "sub/../../evil.py", "~/evil.py",
                                   "./../evil.py", "..", "evil.py/..", "sub\\..\\..\\evil.py", "", " evil",
                                   "evil.py\n", "a..b"])
def test_imports_that_leave_the_studys_folder_are_refused_unrun(study_dir, tmp_path, entry):
    mark = tmp_path / "mark"
    (tmp_path / "evil.py").write_text(MARKER.format(path=str(mark)))
    entry = entry.replace("/ABS", str(tmp_path))
    path = point_study(study_dir, f"imports = [{json.dumps(entry)}]")
    with pytest.raises(ConfigError, match=r"point.toml:\d+: study.imports.*module names .* or files beside the "
                                          r"study.*refused"):
        load_study(path)
    assert not mark.exists()


def test_a_link_out_of_the_folder_is_refused_unrun(study_dir, tmp_path):
    mark = tmp_path / "mark"
    (tmp_path / "evil.py").write_text(MARKER.format(path=str(mark)))
    os.symlink(tmp_path / "evil.py", study_dir / "my_plugins.py")
    with pytest.raises(ConfigError, match="leads out of the study's folder"):
        load_study(point_study(study_dir, 'imports = ["my_plugins"]'))
    assert not mark.exists()


@pytest.mark.parametrize("entry", ["my_plugins", "my_plugins.py", "sub/my_plugins.py", "sub.my_plugins"])
def test_module_names_and_files_beside_the_study_are_imported(study_dir, entry):
    where = study_dir / ("sub" if "sub" in entry else "") / "my_plugins.py"
    where.parent.mkdir(exist_ok=True)
    where.write_text(PLUGINS)
    import sys

    sys.modules.pop("my_plugins", None)
    config = load_study(point_study(study_dir, f"imports = [{json.dumps(entry)}]"))
    assert config.imports == (str(where),) and "test-point" in hocbf.plugins("systems")
    sys.modules.pop("my_plugins", None)


def test_an_installed_module_name_is_still_imported(study_dir):
    config = load_study(point_study(study_dir, 'imports = ["hocbf_plugins.unicycle"]'))
    assert config.imports == ("hocbf_plugins.unicycle",)


# --- policy zips ------------------------------------------------------------------------------------------

SHIPPED = Path(__file__).resolve().parents[1] / "studies" / "policies" / "unicycle-trpo.zip"


class _Run:
    """A pickle that, when loaded, writes ``path`` (what a hostile policy file would do)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (exec, (f"import pathlib; pathlib.Path({self.path!r}).write_text('ran')",))


def _hostile(zip_in: Path, zip_out: Path, mark: Path, keys=("policy_class", "observation_space", "action_space",
                                                             "lr_schedule", "_last_obs", "ep_info_buffer")) -> None:
    """``zip_in`` with the pickles of ``keys`` replaced by `_Run` (their readable fields kept)."""
    with zipfile.ZipFile(zip_in) as src, zipfile.ZipFile(zip_out, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "data":
                table = json.loads(data)
                for key in keys:
                    table[key][":serialized:"] = base64.b64encode(pickle.dumps(_Run(mark))).decode()
                data = json.dumps(table).encode()
            dst.writestr(name, data)


def _model_zip(tmp_path: Path, algo: str, **kwargs) -> Path:
    """An untrained ``algo`` policy on a (3,)-state, (1,)-action box, saved by SB3."""
    import gymnasium as gym
    import numpy as np

    import importlib

    from hocbf_plugins.policy_controller import ALGOS

    class Box3(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

        def reset(self, *, seed=None, options=None):
            return np.zeros(3), {}

        def step(self, action):
            return np.zeros(3), 0.0, False, False, {}

    cls = getattr(importlib.import_module(ALGOS[algo]), algo)
    extra = {"PPO": {"n_steps": 64, "batch_size": 32}, "A2C": {"n_steps": 8}}.get(algo, {"learning_starts": 10**6})
    model = cls("MlpPolicy", Box3(), device="cpu", seed=0, **extra, **kwargs)
    path = tmp_path / f"{algo}.zip"
    model.save(path)
    return path


def test_a_hostile_policy_zip_loads_without_running_its_pickles(tmp_path):
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import TRPO

    from hocbf_plugins.policy_controller import PolicyController

    mark = tmp_path / "mark"
    _hostile(SHIPPED, tmp_path / "hostile.zip", mark)
    import torch

    honest = PolicyController(hocbf.make_system("unicycle"), str(SHIPPED))
    controller = PolicyController(hocbf.make_system("unicycle"), str(tmp_path / "hostile.zip"))
    assert not mark.exists()
    x = torch.randn(16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    t = torch.zeros(16, dtype=torch.float64)
    assert torch.equal(controller(x, t), honest(x, t))  # the same weights, the same actions
    with warnings.catch_warnings():  # what SB3's own load does with the same file: the pickle runs
        warnings.simplefilter("ignore")
        with contextlib.suppress(Exception):
            TRPO.load(tmp_path / "hostile.zip", device="cpu")
    assert mark.read_text() == "ran"


@pytest.mark.parametrize("algo", ["PPO", "SAC", "TD3", "TQC", "A2C"])
def test_every_algorithm_loads_safely_and_acts_as_saved(tmp_path, algo):
    pytest.importorskip("sb3_contrib")
    import importlib

    import torch

    from hocbf_plugins.policy_controller import ALGOS, PolicyController

    path = _model_zip(tmp_path, algo)
    mark = tmp_path / "mark"
    _hostile(path, tmp_path / "hostile.zip", mark, keys=("policy_class", "observation_space", "action_space"))
    controller = PolicyController(hocbf.make_system("unicycle"), str(tmp_path / "hostile.zip"), algo=algo)
    assert not mark.exists()
    saved = getattr(importlib.import_module(ALGOS[algo]), algo).load(path, device="cpu")
    x = torch.randn(8, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    want = torch.as_tensor(saved.predict(x.numpy(), deterministic=True)[0], dtype=torch.float64)
    torch.testing.assert_close(controller(x, torch.zeros(8, dtype=torch.float64)), want.reshape(8, 1),
                               rtol=1e-6, atol=1e-6)


def test_a_policy_that_needs_a_pickled_object_is_refused(tmp_path):
    pytest.importorskip("sb3_contrib")
    import torch

    from hocbf_plugins.policy_controller import PolicyController

    uni = hocbf.make_system("unicycle")
    relu = _model_zip(tmp_path, "PPO", policy_kwargs={"activation_fn": torch.nn.ReLU, "net_arch": [8]})
    assert isinstance(PolicyController(uni, str(relu), algo="PPO").model.policy.mlp_extractor.policy_net[1],
                      torch.nn.ReLU)  # a class hocbf knows by name is rebuilt
    odd = _model_zip(tmp_path, "PPO", policy_kwargs={"activation_fn": torch.nn.Hardtanh, "net_arch": [8]})
    with pytest.raises(ConfigError, match="policy_kwargs.activation_fn is a pickled object"):
        PolicyController(uni, str(odd), algo="PPO")
    with zipfile.ZipFile(SHIPPED) as src, zipfile.ZipFile(tmp_path / "dict.zip", "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "data":
                table = json.loads(data)
                table["observation_space"][":type:"] = "<class 'gymnasium.spaces.dict.Dict'>"
                table["policy_class"]["__module__"] = "somewhere.else"
                data = json.dumps(table).encode()
            dst.writestr(name, data)
    with pytest.raises(ConfigError, match="policy class from module 'somewhere.else'"):
        PolicyController(uni, str(tmp_path / "dict.zip"))


# --- the security page --------------------------------------------------------------------------------

def test_the_security_page_is_in_the_docs_and_names_what_exists():
    import re

    root = Path(__file__).resolve().parents[1]
    page = (root / "docs" / "security.md").read_text()
    assert "Security: security.md" in (root / "mkdocs.yml").read_text()
    for heading in ("## A study file", "## A run folder", "## A checkpoint", "## A policy zip", "## The kernel cache"):
        assert heading in page
    for test in set(re.findall(r"tests/test_\w+\.py", page)):
        assert (root / test).is_file(), test
    from hocbf.fastpath import cbuild
    from hocbf.study import config

    from hocbf_plugins import policy_controller

    assert callable(config.check_imports) and callable(cbuild.untrusted) and callable(policy_controller.safe_objects)
    assert "(security.md)" in (root / "docs" / "rl.md").read_text()
