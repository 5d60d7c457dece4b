"""Nothing foreign run (issue 21): a study imports only code beside it, and a policy zip's pickles never run."""
from __future__ import annotations

import base64
import json
import os
import pickle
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
