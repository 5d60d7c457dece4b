"""The Savitzky–Golay window chosen from the noise level: near the best fixed window, wider with more noise."""
from __future__ import annotations

import numpy as np
import pytest

from hocbf import ConfigError
from hocbf.learning import Differentiator, TrainConfig, choose_window, differentiate, noise_level

DT, T, B = 0.2, 400, 20


def _signal(noise: float, seed: int = 0):
    """``h = sin(0.5t + φ) + 0.3 cos(1.3t + 2φ)`` with white noise of std ``noise``, and its exact ``h''``."""
    rng = np.random.default_rng(seed)
    t = DT * np.arange(T + 1)
    phase = rng.uniform(0, 6, (B, 1))
    h = np.sin(0.5 * t + phase) + 0.3 * np.cos(1.3 * t + 2 * phase) + noise * rng.normal(size=(B, T + 1))
    d2 = -0.25 * np.sin(0.5 * t + phase) - 0.507 * np.cos(1.3 * t + 2 * phase)
    return t, h, d2


def _rms(t, h, d2, diff, noise_std=None):
    out = differentiate(h, t, np.zeros((B, T, 1)), np.full(B, T), 2, diff, noise_std=noise_std)
    return float(np.sqrt(np.mean((out.derivs[:, 1] - d2[out.state, out.step]) ** 2))), out


@pytest.mark.parametrize("noise", [0.0, 0.002, 0.01, 0.05])
@pytest.mark.parametrize("declared", [True, False])
def test_auto_window_is_near_the_best_fixed_one(noise, declared):
    t, h, d2 = _signal(noise)
    fixed = {w: _rms(t, h, d2, Differentiator("savgol", window=w))[0] for w in range(2, 31)}
    best = min(fixed.values())
    err, out = _rms(t, h, d2, Differentiator("savgol"), noise_std=noise if declared else None)
    assert err <= 1.25 * best, (out.window, err, min(fixed, key=fixed.get), best)
    assert fixed[2] > 1.5 * best or noise < 0.005  # the narrowest window is far off once there is noise
    if declared:
        assert out.noise_std == noise
    else:
        assert out.noise_std == pytest.approx(noise, rel=0.1, abs=3e-4)


def test_auto_window_grows_with_the_noise():
    windows = [_rms(*_signal(s), Differentiator("savgol"), noise_std=s)[1].window for s in (0.0, 0.002, 0.01, 0.05, 0.2)]
    assert windows == sorted(windows) and windows[-1] >= windows[0] + 4, windows


def test_noise_level_is_estimated_from_the_data():
    for s in (0.003, 0.03):
        _, h, _ = _signal(s, seed=3)
        assert noise_level(h, np.full(B, T), 4) == pytest.approx(s, rel=0.1)


def test_auto_is_the_savgol_default_and_too_few_samples_are_named():
    assert TrainConfig(diff_method="savgol").differentiator().auto and Differentiator("savgol").auto
    assert not Differentiator("savgol", window=4).auto and not Differentiator().auto
    t, h, _ = _signal(0.01)
    with pytest.raises(ConfigError, match='window "auto".*at least 25 samples.*longest has 21.*diff_window'):
        choose_window(h[:, :21], t[:21], np.full(B, 20), 2, Differentiator("savgol"))
    with pytest.raises(ConfigError, match='integer >= 1 or "auto"'):
        Differentiator("savgol", window="wide")
    with pytest.raises(ConfigError, match='"auto"'):
        TrainConfig(diff_method="savgol", diff_window=0)
