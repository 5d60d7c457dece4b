"""A learned residual's dense network fused into the generated kernel (standardization folded in).

`dense_network` reads an `MLPResidual` (or its `without_margin` view) as float64 layers: the input
standardization folded into the first layer (``W/σ``, ``b − W μ/σ``) and the output scales into the
last (``Δ = μ_out + s_out·o``, ``Σ = s_Σ·o``). The kernel then computes, per tile of `TILE`
states, the traced features, the layers as register-blocked C loops, and the remainder row.
An ensemble (`MLPResidual` with ``members > 1``) is `DenseEnsemble`: each member a `DenseNetwork` on
the same features, then `c_ensemble` combines them per state as `MLPResidual.forward` does (the mean
faded by the trust ``λ(s)``, the margin ``κ·min(s, FADE·level)``). `DenseResidual` is the same float64
network in torch: the reference the kernel is validated against (a float32 network is computed in
float64, so it differs from torch's float32 forward by that rounding, checked at `FLOAT32_TOL`).
Models it does not know stay in torch (the input ``r``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..residual import Remainder, ResidualModel

#: states per tile of the fused network (a multiple of the micro-kernel's 4 states)
TILE = 16
#: output columns per micro-kernel block (each layer's width is padded to a multiple)
BLOCK = 16  # two vectors of 8 doubles in `C_SOURCE`
#: activations the kernel computes (`C_SOURCE`), by `MLPResidual.activation`
ACTIVATIONS = {"tanh": 1, "relu": 2, "silu": 3}
#: the fused float64 network against the model's own forward, for a float32 network
FLOAT32_TOL = 1e-4


@dataclass
class DenseNetwork:
    """``features(x, t) → z: (B, d)``, then ``layers`` ``(W: (out, in), b: (out,))`` with ``activation``
    between them; ``columns[j]``: the remainder row's column ``j`` (``[Δ (r), Σ (m), margin]``) as
    ``("o", k)`` (output ``k``) or ``("c", value)``."""

    features: Any
    layers: list[tuple[np.ndarray, np.ndarray]]
    activation: str
    columns: list[tuple[str, float]]

    @property
    def widths(self) -> list[int]:
        return [self.layers[0][0].shape[1]] + [w.shape[0] for w, _ in self.layers]


@dataclass
class DenseEnsemble:
    """``members`` `DenseNetwork` s (each ``z → [Δ_k (nd), Σ_k (m)]``, scales folded in) on one ``features``,
    combined as `MLPResidual.forward`: chain ``weights (nd,)``, input reach ``u_bound (m,)``, the spread
    ``floor``, the trust ``level``, ``kappa`` (0: no spread margin) and the constant margin ``flat``."""

    features: Any
    members: list[DenseNetwork]
    relative_degree: int
    n_delta: int
    m: int
    weights: np.ndarray
    u_bound: np.ndarray
    floor: float
    level: float
    kappa: float
    flat: float

    @property
    def columns(self) -> list[tuple[str, float]]:
        """The combined row ``[Δ (r), Σ (m), margin]``, column ``j`` at output ``j`` of `c_ensemble`."""
        return [("o", j) for j in range(self.relative_degree + self.m + 1)]

    @property
    def activation(self) -> str:
        return self.members[0].activation


@dataclass
class FusedNetwork:
    """One fused network of a kernel: its layers, its traced ``features`` and its first column of ``r``."""

    dense: DenseNetwork | DenseEnsemble
    features: Any
    offset: int


def folded(layers: list[tuple[np.ndarray, np.ndarray]], res: Any, m: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``layers`` with ``res``'s input standardization folded into the first and its output scales into the last."""
    mean, std = res.in_mean.double().cpu().numpy(), res.in_std.double().cpu().numpy()
    w, b = layers[0]
    layers[0] = (w / std, b - (w / std) @ mean)
    scale = np.concatenate([res.out_scale.double().cpu().numpy(), res.sigma_scale.double().cpu().numpy()])
    shift = np.concatenate([res.out_mean.double().cpu().numpy(), np.zeros(m)])
    w, b = layers[-1]
    layers[-1] = (w * scale[:, None], shift + scale * b)
    return layers


def _ensemble(res: Any, relative_degree: int, m: int, margin: bool) -> DenseEnsemble:
    """The fused form of an ensemble `MLPResidual` (``margin``: the model's margin is on)."""
    net = res.net
    members = []
    for k in range(res.members):
        layers = [(w[k].detach().double().cpu().numpy().copy(), b[k, 0].detach().double().cpu().numpy().copy())
                  for w, b in zip(net.weights, net.biases)]
        members.append(DenseNetwork(res.featurize, folded(layers, res, m), res.activation,
                                    [("o", j) for j in range(res.n_delta + m)]))
    on = margin and res.use_margin
    return DenseEnsemble(res.featurize, members, relative_degree, res.n_delta, m,
                         res.chain_weights.double().cpu().numpy().copy(), res.u_bound.double().cpu().numpy().copy(),
                         float(res.spread_floor), float(res.trust_level),
                         float(res.kappa) if on and float(res.kappa) > 0 else 0.0,
                         float(res.margin) if on else 0.0)


def dense_network(res: ResidualModel, relative_degree: int, m: int) -> DenseNetwork | str:
    """The fused form of ``res``, or why it has none."""
    from ..learning.mlp import MLPResidual, WithoutMargin

    margin = True
    if isinstance(res, WithoutMargin):
        res, margin = res.model, False
    if type(res) is not MLPResidual:
        return f"residual {type(res).__name__} is not an MLPResidual"
    if res.activation not in ACTIVATIONS:
        return f"activation {res.activation!r} is not fused (only {sorted(ACTIVATIONS)})"
    if res.members > 1:
        with torch.no_grad():
            return _ensemble(res, relative_degree, m, margin)
    linears = [mod for mod in res.net if isinstance(mod, torch.nn.Linear)]
    with torch.no_grad():
        layers = [(lin.weight.detach().double().cpu().numpy().copy(), lin.bias.detach().double().cpu().numpy().copy())
                  for lin in linears]
        layers = folded(layers, res, m)
        value = float(res.margin) if (margin and res.use_margin) else 0.0
    nd = res.n_delta
    columns: list[tuple[str, float]] = [("c", 0.0)] * (relative_degree - nd) + [("o", k) for k in range(nd)]
    columns += [("o", nd + k) for k in range(m)] + [("c", value)]
    return DenseNetwork(res.featurize, layers, res.activation, columns)


def versions(res: ResidualModel | None) -> tuple:
    """What the fused form of ``res`` was read from: its tensors' in-place versions and margin switch
    (``()`` for a model that is not fused), so that training it in place retraces."""
    from ..learning.mlp import MLPResidual, WithoutMargin

    model = res.model if isinstance(res, WithoutMargin) else res
    if type(model) is not MLPResidual:
        return ()
    return (model.use_margin, *((id(v), v._version) for v in (*model.parameters(), *model.buffers())))


class DenseResidual(ResidualModel):
    """A `DenseNetwork` in float64 torch: ``(x, t) → Remainder`` (the fused kernel's reference)."""

    def __init__(self, net: DenseNetwork | DenseEnsemble, relative_degree: int, m: int) -> None:
        super().__init__(relative_degree, m)
        self.dense = net
        nets = net.members if isinstance(net, DenseEnsemble) else [net]
        self.weights = [[(torch.from_numpy(w), torch.from_numpy(b)) for w, b in n.layers] for n in nets]

    def _outputs(self, z: Tensor, weights: list[tuple[Tensor, Tensor]]) -> Tensor:
        act = {"tanh": torch.tanh, "relu": torch.relu, "silu": torch.nn.functional.silu}[self.dense.activation]
        h = z
        for i, (w, b) in enumerate(weights):
            h = h @ w.T + b
            if i < len(weights) - 1:
                h = act(h)
        return h

    def forward(self, x: Tensor, t: Tensor) -> Remainder:
        z = self.dense.features(x, t).to(torch.float64)
        r, m = self.relative_degree, self.control_dim
        if isinstance(self.dense, DenseEnsemble):
            return self._combined(torch.stack([self._outputs(z, w) for w in self.weights]))
        h = self._outputs(z, self.weights[0])
        cols = torch.stack([h[:, int(v)] if kind == "o" else torch.full_like(h[:, 0], v)
                            for kind, v in self.dense.columns], 1)
        return Remainder(cols[:, :r], cols[:, r:r + m], cols[:, r + m])

    def _combined(self, o: Tensor) -> Remainder:
        """`MLPResidual.forward`'s combination of the members' outputs ``o: (K, B, nd + m)``."""
        from ..learning.ensemble import capped, spread, trust_weight

        ens, f64 = self.dense, torch.float64
        nd = ens.n_delta
        d, sigma = o[..., :nd], o[..., nd:]
        level = torch.tensor(ens.level, dtype=f64)
        s = spread(d, sigma, torch.from_numpy(ens.weights), torch.from_numpy(ens.u_bound)) + ens.floor
        lam = trust_weight(s, level)
        d, sigma = lam[:, None] * d.mean(0), lam[:, None] * sigma.mean(0)
        margin = ens.kappa * capped(s, level) + ens.flat
        delta = torch.cat([d.new_zeros(d.shape[0], self.relative_degree - nd), d], -1)
        return Remainder(delta, sigma, margin)


def agrees(res: ResidualModel, dense: DenseResidual, x: Tensor, t: Tensor) -> str | None:
    """Why the folded float64 network differs from ``res``'s own forward (``None``: it agrees)."""
    float32 = any(p.dtype == torch.float32 for p in res.parameters())
    tol = FLOAT32_TOL if float32 else 1e-9
    with torch.no_grad():
        want, got = res(x, t), dense(x, t)
    for name in ("delta", "sigma", "margin"):
        w, g = getattr(want, name), getattr(got, name)
        w = torch.zeros_like(g) if w is None else w.to(g)
        err = float(((g - w).abs() / (1 + w.abs())).max())
        if not err <= tol:
            return f"the folded network's {name} differs from the residual's by {err:.3g}"
    return None


def padded(n: int) -> int:
    """``n`` rounded up to a multiple of `BLOCK`."""
    return -(-n // BLOCK) * BLOCK


def padded_widths(net: DenseNetwork) -> list[int]:
    """The layer widths the kernel computes: the inputs as they are, every output padded to `BLOCK`."""
    return [net.widths[0]] + [padded(w) for w in net.widths[1:]]


def flat_members(nets: list[DenseNetwork | DenseEnsemble]) -> list[DenseNetwork]:
    """The dense networks of ``nets`` in the kernel's order (an ensemble's members in turn)."""
    return [member for net in nets for member in (net.members if isinstance(net, DenseEnsemble) else [net])]


def packed_weights(nets: list[DenseNetwork | DenseEnsemble]) -> Tensor:
    """Every layer of ``nets`` as the kernel reads them: ``Wᵀ`` (in × out) then ``b``, padded, one float64 vector."""
    parts = []
    for net in flat_members(nets):
        widths = padded_widths(net)
        for li, (w, b) in enumerate(net.layers):
            wt = np.zeros((widths[li], widths[li + 1]))
            wt[:w.shape[1], :w.shape[0]] = w.T
            bias = np.zeros(widths[li + 1])
            bias[:b.shape[0]] = b
            parts += [wt.reshape(-1), bias]
    return torch.from_numpy(np.concatenate(parts)).contiguous()


def c_network(index: int | str, net: DenseNetwork, offset: int) -> tuple[str, int, int, int]:
    """C of ``hocbf_net{index}(ns, Z: (TILE, K), O: (TILE, N), w)`` (its layers at ``w + offset``), with
    its padded input and output widths and the offset after its layers."""
    widths = padded_widths(net)
    calls = []
    for li in range(len(net.layers)):
        k, n = widths[li], widths[li + 1]
        src = "Z" if li == 0 else f"H{li - 1}"
        dst = "O" if li == len(net.layers) - 1 else f"H{li}"
        act = 0 if li == len(net.layers) - 1 else ACTIVATIONS[net.activation]
        calls.append(f"    hocbf_dense(ns, {k}, {n}, {src}, w + {offset}, w + {offset + k * n}, {dst}, {act});")
        offset += k * n + n
    hidden = [f"    double H{li}[{TILE * widths[li + 1]}] __attribute__((aligned(64)));"
              for li in range(len(net.layers) - 1)]
    fn = [f"static void hocbf_net{index}(int64_t ns, const double* restrict Z, double* restrict O, "
          "const double* restrict w) {", *hidden, *calls, "}"]
    return "\n".join(fn), widths[0], widths[-1], offset


def c_ensemble(index: int, ens: DenseEnsemble, n_out: int) -> str:
    """C of ``hocbf_ens{index}(nt, O, R)``: each state's row ``R: (TILE, r + m + 1)`` from the members' outputs
    ``O[k]: (TILE, n_out)``, as `MLPResidual.forward` (two-pass standard deviations, ``K − 1`` in the divisor)."""
    from ..learning.ensemble import FADE

    K, nd, m, r = len(ens.members), ens.n_delta, ens.m, ens.relative_degree
    nc = r + m + 1
    arr = lambda v: "{" + ", ".join(repr(float(a)) for a in v) + "}"  # noqa: E731
    lam = (f"(({FADE!r} - sp / {ens.level!r}) / {FADE - 1.0!r})" if ens.level > 0 else "1.0")
    cap = f"fmin(sp, {FADE * ens.level!r})" if ens.level > 0 else "sp"
    return "\n".join([
        f"static void hocbf_ens{index}(int64_t nt, const double* const* O, double* restrict R) {{",
        f"    static const double W[{nd}] = {arr(ens.weights)}, U[{m}] = {arr(ens.u_bound)};",
        "    for (int64_t s = 0; s < nt; ++s) {",
        f"        double mean[{nd + m}], wd[{K}], wm = 0.0, sp = 0.0, v, e;",
        f"        for (int c = 0; c < {nd + m}; ++c) {{ v = 0.0; for (int k = 0; k < {K}; ++k) v += O[k][s * {n_out} + c];"
        f" mean[c] = v / {K}.0; }}",
        f"        for (int k = 0; k < {K}; ++k) {{ v = 0.0; for (int c = 0; c < {nd}; ++c) v += O[k][s * {n_out} + c] * W[c];"
        " wd[k] = v; wm += v; }",
        f"        wm /= {K}.0; v = 0.0;",
        f"        for (int k = 0; k < {K}; ++k) {{ e = wd[k] - wm; v += e * e; }}",
        f"        sp = sqrt(v / {K - 1}.0);",
        f"        for (int i = 0; i < {m}; ++i) {{ v = 0.0; for (int k = 0; k < {K}; ++k) {{"
        f" e = O[k][s * {n_out} + {nd} + i] - mean[{nd} + i]; v += e * e; }} sp += sqrt(v / {K - 1}.0) * U[i]; }}",
        f"        sp += {ens.floor!r};",
        f"        double lam = {lam}; lam = lam < 0.0 ? 0.0 : (lam > 1.0 ? 1.0 : lam);",
        f"        double* restrict row = R + s * {nc};",
        f"        for (int c = 0; c < {r - nd}; ++c) row[c] = 0.0;",
        f"        for (int c = 0; c < {nd + m}; ++c) row[{r - nd} + c] = lam * mean[c];",
        f"        row[{r + m}] = {ens.kappa!r} * {cap} + {ens.flat!r};",
        "    }", "}"])


#: the dense layer (register-blocked over 4 states × `BLOCK` columns) and the activations, compiled
#: for the CPU's vector units where GCC can (target clones) and with contraction allowed: the
#: network's sums are in another order than torch's anyway, so FMA changes nothing that was exact
C_SOURCE = rf"""
#define HOCBF_TILE {TILE}
#include <string.h>
static inline double hocbf_exp(double x) {{
    x = x < -708.0 ? -708.0 : (x > 709.0 ? 709.0 : x);
    double kd = x * 1.4426950408889634 + 0x1.8p52;
    int64_t ki;
    memcpy(&ki, &kd, 8);
    kd -= 0x1.8p52;
    const double r = (x - kd * 6.93147180369123816490e-01) - kd * 1.90821492927058770002e-10;
    double p = 1.0 / 6227020800.0;
    p = p * r + 1.0 / 479001600.0; p = p * r + 1.0 / 39916800.0; p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0; p = p * r + 1.0 / 40320.0; p = p * r + 1.0 / 5040.0; p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0; p = p * r + 1.0 / 24.0; p = p * r + 1.0 / 6.0; p = p * r + 0.5; p = p * r + 1.0;
    p = p * r + 1.0;
    const int64_t e = (ki - (int64_t)0x4338000000000000LL + 1023) << 52;
    double scale;
    memcpy(&scale, &e, 8);
    return p * scale;
}}
static inline double hocbf_tanh(double v) {{
    const double e = hocbf_exp(-2.0 * fabs(v));
    const double a = (1.0 - e) / (1.0 + e);
    return v != v ? v : (v < 0 ? -a : a);
}}
/* Y = act(X W + b) for ns states (a multiple of 4) of K inputs and N outputs (a multiple of {BLOCK}):
   per block of 8 states (then 4 for the rest) x 2 vectors of L lanes, 16 (8) accumulators in registers;
   each output is summed over k in order, whatever the blocking. */
#define HOCBF_DENSE(NAME, ATTRS, L)                                                                       \
typedef double NAME##_v __attribute__((vector_size(8 * L), aligned(8)));                                 \
ATTRS static void NAME(int64_t ns, int64_t K, int64_t N, const double* restrict X,                      \
                       const double* restrict W, const double* restrict bias, double* restrict Y, int act) {{ \
    for (int64_t j0 = 0; j0 < N; j0 += 2 * L) {{                                                         \
        const NAME##_v b0 = *(const NAME##_v*)(bias + j0), b1 = *(const NAME##_v*)(bias + j0 + L);      \
        int64_t s0 = 0;                                                                                 \
        for (; s0 + 8 <= ns; s0 += 8) {{                                                                  \
            NAME##_v c00 = b0, c01 = b1, c10 = b0, c11 = b1, c20 = b0, c21 = b1, c30 = b0, c31 = b1;    \
            NAME##_v c40 = b0, c41 = b1, c50 = b0, c51 = b1, c60 = b0, c61 = b1, c70 = b0, c71 = b1;    \
            const double* restrict x0 = X + s0 * K;                                                     \
            for (int64_t k = 0; k < K; ++k) {{                                                           \
                const NAME##_v w0 = *(const NAME##_v*)(W + k * N + j0);                                  \
                const NAME##_v w1 = *(const NAME##_v*)(W + k * N + j0 + L);                              \
                double a = x0[k]; c00 += a * w0; c01 += a * w1;                                          \
                a = x0[K + k]; c10 += a * w0; c11 += a * w1;                                             \
                a = x0[2 * K + k]; c20 += a * w0; c21 += a * w1;                                         \
                a = x0[3 * K + k]; c30 += a * w0; c31 += a * w1;                                         \
                a = x0[4 * K + k]; c40 += a * w0; c41 += a * w1;                                         \
                a = x0[5 * K + k]; c50 += a * w0; c51 += a * w1;                                         \
                a = x0[6 * K + k]; c60 += a * w0; c61 += a * w1;                                         \
                a = x0[7 * K + k]; c70 += a * w0; c71 += a * w1;                                         \
            }}                                                                                           \
            double* y = Y + s0 * N + j0;                                                                \
            *(NAME##_v*)y = c00; *(NAME##_v*)(y + L) = c01; *(NAME##_v*)(y + N) = c10;                   \
            *(NAME##_v*)(y + N + L) = c11; *(NAME##_v*)(y + 2 * N) = c20; *(NAME##_v*)(y + 2 * N + L) = c21; \
            *(NAME##_v*)(y + 3 * N) = c30; *(NAME##_v*)(y + 3 * N + L) = c31;                            \
            *(NAME##_v*)(y + 4 * N) = c40; *(NAME##_v*)(y + 4 * N + L) = c41; *(NAME##_v*)(y + 5 * N) = c50; \
            *(NAME##_v*)(y + 5 * N + L) = c51; *(NAME##_v*)(y + 6 * N) = c60; *(NAME##_v*)(y + 6 * N + L) = c61; \
            *(NAME##_v*)(y + 7 * N) = c70; *(NAME##_v*)(y + 7 * N + L) = c71;                            \
        }}                                                                                               \
        for (; s0 < ns; s0 += 4) {{                                                                       \
            NAME##_v c00 = b0, c01 = b1, c10 = b0, c11 = b1, c20 = b0, c21 = b1, c30 = b0, c31 = b1;    \
            const double* restrict x0 = X + s0 * K;                                                     \
            for (int64_t k = 0; k < K; ++k) {{                                                           \
                const NAME##_v w0 = *(const NAME##_v*)(W + k * N + j0);                                  \
                const NAME##_v w1 = *(const NAME##_v*)(W + k * N + j0 + L);                              \
                const double a0 = x0[k], a1 = x0[K + k], a2 = x0[2 * K + k], a3 = x0[3 * K + k];          \
                c00 += a0 * w0; c01 += a0 * w1; c10 += a1 * w0; c11 += a1 * w1;                          \
                c20 += a2 * w0; c21 += a2 * w1; c30 += a3 * w0; c31 += a3 * w1;                          \
            }}                                                                                           \
            double* y = Y + s0 * N + j0;                                                                \
            *(NAME##_v*)y = c00; *(NAME##_v*)(y + L) = c01; *(NAME##_v*)(y + N) = c10;                   \
            *(NAME##_v*)(y + N + L) = c11; *(NAME##_v*)(y + 2 * N) = c20; *(NAME##_v*)(y + 2 * N + L) = c21; \
            *(NAME##_v*)(y + 3 * N) = c30; *(NAME##_v*)(y + 3 * N + L) = c31;                            \
        }}                                                                                               \
    }}                                                                                                   \
    if (act == 1)                                                                                       \
        for (int64_t k = 0; k < ns * N; ++k) Y[k] = hocbf_tanh(Y[k]);                                    \
    else if (act == 2)                                                                                  \
        for (int64_t k = 0; k < ns * N; ++k) Y[k] = (Y[k] != Y[k] || Y[k] > 0.0) ? Y[k] : 0.0;           \
    else if (act == 3)                                                                                  \
        for (int64_t k = 0; k < ns * N; ++k) Y[k] = Y[k] / (1.0 + hocbf_exp(-Y[k]));                     \
}}
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
HOCBF_DENSE(hocbf_dense_v8, __attribute__((target("arch=x86-64-v4"), optimize("O3", "fp-contract=fast"), flatten)), 8)
HOCBF_DENSE(hocbf_dense_v4, __attribute__((target("arch=x86-64-v3"), optimize("O3", "fp-contract=fast"), flatten)), 4)
HOCBF_DENSE(hocbf_dense_v2, , 2)
static void hocbf_dense(int64_t ns, int64_t K, int64_t N, const double* restrict X, const double* restrict W,
                        const double* restrict bias, double* restrict Y, int act) {{
    if (__builtin_cpu_supports("avx512f")) hocbf_dense_v8(ns, K, N, X, W, bias, Y, act);
    else if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) hocbf_dense_v4(ns, K, N, X, W, bias, Y, act);
    else hocbf_dense_v2(ns, K, N, X, W, bias, Y, act);
}}
#else
HOCBF_DENSE(hocbf_dense, , 2)
#endif
"""
