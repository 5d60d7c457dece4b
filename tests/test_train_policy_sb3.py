"""`hocbf train-policy` exposes SB3 as its users expect: their callbacks run, SB3's logger writes CSV (or
TensorBoard) where asked, and ``--help`` prints the real default budget."""
from __future__ import annotations

import numpy as np
import pytest

from hocbf.cli import TRAIN_STEPS, main, parser

pytest.importorskip("sb3_contrib", reason="the rl extra is not installed")
pytest.importorskip("gymnasium", reason="the rl extra is not installed")
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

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


class FirstObs(BaseCallback):
    """Keeps the observation SB3 starts its first rollout from."""

    def _on_training_start(self) -> None:
        self.first = self.model._last_obs.copy()

    def _on_step(self) -> bool:
        return True


def test_starts_and_intervention_penalty_reach_the_training_env(tmp_path):
    from hocbf.cli import TRAIN_STARTS, WORKSPACE_MARGIN
    from hocbf.envs import Reward, from_study
    from hocbf.envs.env import STARTS
    from hocbf.envs.env import WORKSPACE_MARGIN as ENV_MARGIN

    assert TRAIN_STARTS == STARTS and WORKSPACE_MARGIN == ENV_MARGIN
    seen = FirstObs()
    report = rl.train_policy("studies/experiment1.toml", out=tmp_path / "w.zip", steps=64, seed=3, progress=False,
                             starts="workspace", shield=True, reward=Reward(intervention=4.0), callbacks=[seen])
    expected, _ = from_study("studies/experiment1.toml", starts="workspace").reset(seed=3)  # make_vec_env's seed
    assert np.array_equal(seen.first[0], expected) and report.starts == "workspace" and report.shielded
    assert "workspace starts" in report.summary()
    default = FirstObs()
    rl.train_policy("studies/experiment1.toml", out=tmp_path / "s.zip", steps=64, seed=3, progress=False,
                    callbacks=[default])
    assert np.array_equal(default.first[0], from_study("studies/experiment1.toml").reset(seed=3)[0])
    narrow = FirstObs()
    rl.train_policy("studies/experiment1.toml", out=tmp_path / "n.zip", steps=64, seed=3, progress=False,
                    starts="workspace", workspace_margin=0.0, callbacks=[narrow])
    expected, _ = from_study("studies/experiment1.toml", starts="workspace", margin=0.0).reset(seed=3)
    assert np.array_equal(narrow.first[0], expected) and not np.array_equal(narrow.first[0], seen.first[0])
    with pytest.raises(Exception, match="--workspace-margin must be a finite number >= 0, got -1"):
        rl.train_policy("studies/experiment1.toml", out=tmp_path / "x.zip", steps=8, starts="workspace",
                        workspace_margin=-1)
    with pytest.raises(Exception, match=r"--starts must be one of \['study', 'workspace'\], got 'all'"):
        rl.train_policy("studies/experiment1.toml", out=tmp_path / "x.zip", steps=8, starts="all")
    with pytest.raises(Exception, match="--intervention-penalty 4 needs --shield"):
        rl.train_policy("studies/experiment1.toml", out=tmp_path / "x.zip", steps=8, reward=Reward(intervention=4))


def test_the_penalty_is_what_the_shielded_learner_is_paid(tmp_path):
    class Paid(BaseCallback):
        def _on_training_start(self) -> None:
            self.rows = []

        def _on_step(self) -> bool:
            info = self.locals["infos"][0]
            self.rows.append((float(self.locals["rewards"][0]), info["intervention_penalty"], info["intervened"]))
            return True

    from hocbf.envs import Reward

    runs = {}
    for weight in (0.0, 3.0):
        paid = Paid()
        rl.train_policy("studies/experiment1.toml", out=tmp_path / f"p{weight}.zip", steps=64, seed=7,
                        progress=False, starts="workspace", workspace_margin=0.0, shield=True,
                        reward=Reward(intervention=weight), callbacks=[paid])  # seed 7: the filter acts
        runs[weight] = np.array(paid.rows)
    free, penalised = runs[0.0], runs[3.0]
    assert (free[:, 1] == 0).all() and free[:, 2].any()  # the filter acted, no one paid for it
    # the first rollout is the same (same seed, same policy before its first update): the reward drops by the
    # penalty exactly on the steps the filter changed the action
    # SB3's vector env keeps rewards in float32: equal to its rounding
    assert np.allclose(penalised[:, 0], free[:, 0] - penalised[:, 1], rtol=1e-6, atol=1e-6)
    assert np.array_equal(penalised[:, 1] > 0, penalised[:, 2].astype(bool))


def test_cli_train_policy_starts_and_penalty_options(tmp_path, capsys):
    out = tmp_path / "cli.zip"
    code = main(["train-policy", "studies/experiment1.toml", "--steps", "64", "--out", str(out), "--no-progress",
                 "--starts", "workspace", "--shield", "--intervention-penalty", "2"])
    assert code == 0 and out.is_file()
    assert "(shielded), workspace starts" in capsys.readouterr().out
    code = main(["train-policy", "studies/experiment1.toml", "--steps", "8", "--out", str(tmp_path / "m.zip"),
                 "--no-progress", "--starts", "workspace", "--workspace-margin", "-2"])
    assert code == 2 and "--workspace-margin must be a finite number >= 0, got -2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train-policy", "studies/experiment1.toml", "--starts", "anywhere"])
    assert "--starts: invalid choice: 'anywhere' (choose from 'study', 'workspace')" in capsys.readouterr().err
    for bad in ("-1", "nan"):
        code = main(["train-policy", "studies/experiment1.toml", "--steps", "8", "--out", str(tmp_path / "b.zip"),
                     "--shield", "--intervention-penalty", bad])
        err = capsys.readouterr().err
        assert code == 2 and f"--intervention-penalty must be a finite number >= 0, got {float(bad)}" in err
    assert not (tmp_path / "b.zip").exists()
