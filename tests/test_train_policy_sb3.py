"""`hocbf train-policy` exposes SB3 as its users expect: their callbacks run, SB3's logger writes CSV (or
TensorBoard) where asked, and ``--help`` prints the real default budget."""
from __future__ import annotations

import pytest

from hocbf.cli import TRAIN_STEPS, main, parser

pytest.importorskip("sb3_contrib", reason="the rl extra is not installed")
pytest.importorskip("gymnasium", reason="the rl extra is not installed")
from hocbf.envs import train as rl  # noqa: E402 - shipped: a broken import of it fails here, not a skip

CALLBACKS = '''
from stable_baselines3.common.callbacks import BaseCallback

SEEN = []


class Count(BaseCallback):
    def _on_step(self):
        SEEN.append(self.num_timesteps)
        return True
'''


def test_help_shows_the_real_default_budget():
    sub = next(a for a in parser()._actions if a.dest == "command")
    text = sub.choices["train-policy"].format_help()
    assert f"(default {rl.DEFAULT_STEPS})" in text and "DEFAULT_STEPS" not in text
    assert TRAIN_STEPS == rl.DEFAULT_STEPS


def test_user_callbacks_run_and_the_logger_writes_csv(tmp_path, monkeypatch, capsys):
    (tmp_path / "my_callbacks.py").write_text(CALLBACKS)
    study = tmp_path / "experiment1.toml"
    from pathlib import Path

    study.write_text((Path(__file__).resolve().parents[1] / "studies" / "experiment1.toml").read_text())
    monkeypatch.chdir(tmp_path)
    code = main(["train-policy", str(study), "--steps", "64", "--out", str(tmp_path / "p.zip"), "--no-progress",
                 "--import", "my_callbacks", "--callback", "my_callbacks:Count", "--log", str(tmp_path / "log")])
    assert code == 0, capsys.readouterr().err
    import sys

    seen = sys.modules["my_callbacks"].SEEN
    assert len(seen) >= 64 and seen[0] == 1
    rows = (tmp_path / "log" / "progress.csv").read_text().splitlines()
    assert len(rows) >= 2 and "time/total_timesteps" in rows[0]


def test_a_bad_callback_or_log_format_is_a_named_error(tmp_path, capsys):
    with pytest.raises(Exception, match="MODULE:NAME"):
        rl.load_callback("nocolon")
    with pytest.raises(Exception, match="--log-format 'xml'"):
        rl.check_log_formats(["xml"])
