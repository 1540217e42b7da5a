"""Fast inference for planning: the VRNN's weights exported to float32 arrays and run by
numba kernels -- the same maths as :meth:`VRNN.rollout` / :meth:`VRNN.encode` up to float32
rounding (tested to agree within 1e-3 px over 90 steps).

Rolling out 64 candidates for 90 steps in eager PyTorch is dominated by per-operation
overhead (~45 small ops per step). The rewrite removes it:

- every weight that multiplies the same vector is concatenated into one matrix, so a vector
  costs one matmul whatever number of layers read it: the top GRU state feeds its own
  hidden-to-hidden gates, the prior's first layer and the decoder's first layer (one matmul);
  phi_z feeds the decoder and the first GRU layer (one matmul); a lower GRU layer's new state
  feeds the next layer's input gates and its own next hidden gates (one matmul);
- the feature standardisation is folded into phi_x's first layer and the target
  de-standardisation into the decoder's output layer;
- one compiled kernel runs the whole rollout: blocked matmuls, pose integration, ego features,
  activations and GRU gates as fused loops, tanh/sigmoid as a vectorisable rational function;
- the candidates are independent, so a rollout is split into chunks run on separate threads
  (the kernel releases the GIL) with no synchronisation between steps.

``benchmarks/bench_model.py`` measures each of these steps.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numba as nb
import numpy as np
import torch

from .features import EGO_SCALE, TWO_PI
from .vrnn import VRNN

F32 = np.float32
MIN_CHUNK = 8  # fewer candidates per thread are not worth a hand-off


def _t(weight: torch.Tensor) -> np.ndarray:
    """A torch Linear weight (out, in) as a C-contiguous float32 (in, out) matrix."""
    return np.ascontiguousarray(weight.detach().double().numpy().T, dtype=F32)


def _v(bias: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(bias.detach().numpy(), dtype=F32)


class Weights(NamedTuple):
    """Fused float32 weights ((in, out) matrices). r = GRU units, e = embedding units,
    c = coder units, z = latent size, L = GRU layers."""

    wx1: np.ndarray  # (8, e) phi_x layer 1 with the standardisation folded in
    bx1: np.ndarray
    wx2: np.ndarray  # (e, e)
    bx2: np.ndarray
    wz1: np.ndarray  # (z, e)
    bz1: np.ndarray
    wz2: np.ndarray  # (e, e)
    bz2: np.ndarray
    wp2: np.ndarray  # (e, e) prior layer 2
    bp2: np.ndarray
    wph: np.ndarray  # (e, 2z) prior heads
    bph: np.ndarray
    wd2: np.ndarray  # (c, c) decoder layer 2
    bd2: np.ndarray
    wdo: np.ndarray  # (c, 4) decoder output, de-standardised to raw changes
    bdo: np.ndarray
    wq: np.ndarray  # (e, c + 3r) phi_z -> [decoder layer 1 | GRU layer 1 input gates]
    bq: np.ndarray  # [decoder layer 1 bias | GRU layer 1 input-gate bias]
    wgx: np.ndarray  # (e, 3r) phi_x -> GRU layer 1 input gates
    bg1: np.ndarray  # (3r,) GRU layer 1 input-gate bias (encoding)
    wmid: np.ndarray  # (max(L-1, 1), r, 6r) h_l -> [layer l+1 input gates | layer l hidden gates]
    bmid: np.ndarray  # (max(L-1, 1), 6r)
    wtop: np.ndarray  # (r, 3r + e + c) h_L -> [hidden gates | prior layer 1 | decoder layer 1]
    # (the decoder's layer-1 bias is in bq, so btop's last c entries are 0)
    btop: np.ndarray
    we1: np.ndarray  # (e, c) phi_x -> encoder layer 1
    wtop_enc: np.ndarray  # (r, 3r + c) h_L -> [hidden gates | encoder layer 1]
    btop_enc: np.ndarray
    we2: np.ndarray  # (c, c) encoder layer 2
    be2: np.ndarray
    wem: np.ndarray  # (c, z) encoder mean head
    bem: np.ndarray
    wzg: np.ndarray  # (e, 3r) phi_z -> GRU layer 1 input gates (encoding)
    residual: np.ndarray  # (1,) 1.0: the decoder gives the change of the change; 0.0: the change


def export_weights(net: VRNN) -> Weights:
    """The fused float32 weights of ``net`` (see :class:`Weights`)."""
    cfg = net.config
    e, r, z = cfg.embed_hidden, cfg.rnn_hidden, cfg.z_dim
    with torch.no_grad():
        x_mean, x_std = net.x_mean.double(), net.x_std.double()
        y_mean, y_std = net.y_mean.double(), net.y_std.double()
        w1, b1 = net.phi_x[0].weight.double(), net.phi_x[0].bias.double()
        wx1 = w1 / x_std  # (e, 8): columns scaled by 1 / std
        bx1 = b1 - (w1 * (x_mean / x_std)).sum(1)
        wo, bo = net.dec_out.weight.double(), net.dec_out.bias.double()
        wdo, bdo = wo * y_std[:, None], bo * y_std + y_mean
        cells = list(net.rnn)
        wih1 = cells[0].weight_ih
        wd1 = net.dec[0].weight
        we1 = net.enc[0].weight
        mids = [torch.cat([cells[i + 1].weight_ih, cells[i].weight_hh], 0) for i in range(len(cells) - 1)]
        bmids = [torch.cat([cells[i + 1].bias_ih, cells[i].bias_hh]) for i in range(len(cells) - 1)]
        if not mids:  # a single GRU layer has no middle: keep a dummy of the right rank
            mids, bmids = [torch.zeros(6 * r, r)], [torch.zeros(6 * r)]
        top = cells[-1]
        return Weights(
            wx1=_t(wx1), bx1=_v(bx1),
            wx2=_t(net.phi_x[2].weight), bx2=_v(net.phi_x[2].bias),
            wz1=_t(net.phi_z[0].weight), bz1=_v(net.phi_z[0].bias),
            wz2=_t(net.phi_z[2].weight), bz2=_v(net.phi_z[2].bias),
            wp2=_t(net.prior[2].weight), bp2=_v(net.prior[2].bias),
            wph=_t(net.prior_head.weight), bph=_v(net.prior_head.bias),
            wd2=_t(net.dec[2].weight), bd2=_v(net.dec[2].bias),
            wdo=_t(wdo), bdo=_v(bdo),
            wq=_t(torch.cat([wd1[:, :e], wih1[:, e:]], 0)),
            bq=_v(torch.cat([net.dec[0].bias, cells[0].bias_ih])),
            wgx=_t(wih1[:, :e]), bg1=_v(cells[0].bias_ih),
            wmid=np.ascontiguousarray(np.stack([_t(m) for m in mids])),
            bmid=np.ascontiguousarray(np.stack([_v(b) for b in bmids])),
            wtop=_t(torch.cat([top.weight_hh, net.prior[0].weight, wd1[:, e:]], 0)),
            btop=_v(torch.cat([top.bias_hh, net.prior[0].bias, torch.zeros_like(net.dec[0].bias)])),
            we1=_t(we1[:, :e]),
            wtop_enc=_t(torch.cat([top.weight_hh, we1[:, e:]], 0)),
            btop_enc=_v(torch.cat([top.bias_hh, net.enc[0].bias])),
            we2=_t(net.enc[2].weight), be2=_v(net.enc[2].bias),
            wem=_t(net.enc_head.weight[:z]), bem=_v(net.enc_head.bias[:z]),
            wzg=_t(wih1[:, e:]),
            residual=np.array([1.0 if cfg.residual else 0.0], F32),
        )


# ----------------------------------------------------------------------------- kernels
#
# Hand-written kernels instead of BLAS: at these sizes (32 x 128 x 128) a register-blocked
# loop runs at the speed of MKL's sgemm, has no call overhead, and -- unlike OpenBLAS called
# from numba's worker threads -- does not fight the threads for the cores.
# error_model="numpy" drops Python's zero-division checks, which otherwise keep LLVM from
# vectorising any loop that divides.

_JIT = dict(cache=True, nogil=True, fastmath=True, error_model="numpy")

# tanh(x) ~ x P(x^2) / Q(x^2) on [-9, 9] (clamped outside, where tanh is 1 in float32): a
# rational fit (Sanathanan-Koerner iteration) with a float32 error below 4e-7. LLVM does not
# vectorise libm's tanh and exp here; with them the GRU gates took ~10x longer.
_TP = tuple(np.float32(v) for v in (9.99999974e-01, 1.30850735e-01, 3.10524930e-03, 1.11707215e-05,
                                    -2.03090449e-08, 5.32745666e-11, -8.63824373e-14))
_TQ = tuple(np.float32(v) for v in (1.0, 4.64183956e-01, 2.45000403e-02, 2.54819853e-04))
_TLIM = np.float32(9.0)
_HALF = np.float32(0.5)
_ONE = np.float32(1.0)
_ZERO = np.float32(0.0)


@nb.njit(**_JIT)
def _tanh(x):
    x = _TLIM if x > _TLIM else (-_TLIM if x < -_TLIM else x)
    x2 = x * x
    p = _TP[0] + x2 * (_TP[1] + x2 * (_TP[2] + x2 * (_TP[3] + x2 * (_TP[4] + x2 * (_TP[5] + x2 * _TP[6])))))
    q = _TQ[0] + x2 * (_TQ[1] + x2 * (_TQ[2] + x2 * _TQ[3]))
    return x * p / q


@nb.njit(**_JIT)
def _sigmoid(x):
    return _HALF + _HALF * _tanh(_HALF * x)


@nb.njit(**_JIT)
def _row(a, i, w, b, o0, relu):
    """o0 = a[i] @ w + b for a single row (an odd batch's last one)."""
    for j in range(w.shape[1]):
        o0[j] = b[j]
    for k in range(a.shape[1]):
        a0, w0 = a[i, k], w[k]
        for j in range(w.shape[1]):
            o0[j] += a0 * w0[j]
    if relu:
        for j in range(w.shape[1]):
            o0[j] = max(o0[j], _ZERO)


@nb.njit(**_JIT)
def _matmul(a, w, b, out, relu):
    """out = a @ w + b (optionally ReLU'd): rows in pairs, inner products in steps of four,
    so each loaded weight row serves two outputs and each output row is updated once per
    four products."""
    n, k_dim = a.shape
    m = w.shape[1]
    k4 = k_dim - k_dim % 4
    for i in range(0, n - 1, 2):
        o0, o1 = out[i], out[i + 1]
        for j in range(m):
            o0[j] = b[j]
            o1[j] = b[j]
        for k in range(0, k4, 4):
            a0, a1, a2, a3 = a[i, k], a[i, k + 1], a[i, k + 2], a[i, k + 3]
            c0, c1, c2, c3 = a[i + 1, k], a[i + 1, k + 1], a[i + 1, k + 2], a[i + 1, k + 3]
            w0, w1, w2, w3 = w[k], w[k + 1], w[k + 2], w[k + 3]
            for j in range(m):
                o0[j] += a0 * w0[j] + a1 * w1[j] + a2 * w2[j] + a3 * w3[j]
                o1[j] += c0 * w0[j] + c1 * w1[j] + c2 * w2[j] + c3 * w3[j]
        for k in range(k4, k_dim):
            a0, c0, w0 = a[i, k], a[i + 1, k], w[k]
            for j in range(m):
                o0[j] += a0 * w0[j]
                o1[j] += c0 * w0[j]
        if relu:
            for j in range(m):
                o0[j] = max(o0[j], _ZERO)
                o1[j] = max(o1[j], _ZERO)
    if n % 2:
        _row(a, n - 1, w, b, out[n - 1], relu)


@nb.njit(**_JIT)
def _gru(gi, gh, h, r):
    """h <- GRU(h) given input gates gi and hidden gates gh (biases included), (B, 3r)."""
    for i in range(h.shape[0]):
        gi_i, gh_i, h_i = gi[i], gh[i], h[i]
        for j in range(r):
            rg = _sigmoid(gi_i[j] + gh_i[j])
            ug = _sigmoid(gi_i[r + j] + gh_i[r + j])
            ng = _tanh(gi_i[2 * r + j] + rg * gh_i[2 * r + j])
            h_i[j] = (_ONE - ug) * ng + ug * h_i[j]


@nb.njit(**_JIT)
def _ego_features(x, y, c, s, goal, obstacles, xr):
    """Write features 4-7 into the row xr for the pose (x, y, c, s) (c, s unnormalised)."""
    norm = math.sqrt(c * c + s * s)
    c, s = c / norm, s / norm
    gx, gy = goal[0] - x, goal[1] - y
    ox, oy = 0.0, 0.0
    best = np.inf
    for k in range(obstacles.shape[0]):
        dx, dy = obstacles[k, 0] - x, obstacles[k, 1] - y
        d2 = dx * dx + dy * dy
        if d2 < best:
            best, ox, oy = d2, dx, dy
    xr[4] = (gx * c - gy * s) / EGO_SCALE
    xr[5] = (gx * s + gy * c) / EGO_SCALE
    xr[6] = (ox * c - oy * s) / EGO_SCALE
    xr[7] = (ox * s + oy * c) / EGO_SCALE


@nb.njit(**_JIT)
def _gru_stack(gi, gh, h, mid, wmid, bmid, top, wtop, btop, r):
    """Update every GRU layer from the first layer's input gates gi, then refresh the
    hidden gates gh and the top layer's fused products ``top`` for the next step."""
    n_layers = h.shape[0]
    for l in range(n_layers):
        _gru(gi, gh[l], h[l], r)
        if l < n_layers - 1:
            _matmul(h[l], wmid[l], bmid[l], mid, False)
            gi[:] = mid[:, : 3 * r]
            gh[l] = mid[:, 3 * r:]
        else:
            _matmul(h[l], wtop, btop, top, False)
            gh[l] = top[:, : 3 * r]


@nb.njit(**_JIT)
def _init_gates(h, gh, mid, wmid, bmid, top, wtop, btop, r):
    """The hidden gates gh and the top products for given states h (L, B, r)."""
    n_layers = h.shape[0]
    for l in range(n_layers - 1):
        _matmul(h[l], wmid[l], bmid[l], mid, False)
        gh[l] = mid[:, 3 * r:]
    _matmul(h[n_layers - 1], wtop, btop, top, False)
    gh[n_layers - 1] = top[:, : 3 * r]


@nb.njit(**_JIT)
def _rollout_chunk(w, h0, state0, goal, obstacles, noise, out):
    """Prior rollout of noise.shape[0] candidates from the encoded state h0 (L, r) and
    state0 = [x, y, cos, sin] of the last pose and the last change; writes poses (B, N, 3)
    into ``out``."""
    (wx1, bx1, wx2, bx2, wz1, bz1, wz2, bz2, wp2, bp2, wph, bph, wd2, bd2, wdo, bdo,
     wq, bq, wgx, _bg1, wmid, bmid, wtop, btop, _we1, _wtop_enc, _btop_enc, _we2, _be2, _wem, _bem, _wzg,
     residual) = w
    keep = residual[0]
    n_b, n_t, n_z = noise.shape
    n_layers, r = h0.shape
    e, c = wp2.shape[0], wd2.shape[0]
    f32 = np.float32
    h = np.empty((n_layers, n_b, r), f32)
    for l in range(n_layers):
        for i in range(n_b):
            h[l, i] = h0[l]
    gh = np.empty((n_layers, n_b, 3 * r), f32)
    mid = np.empty((n_b, 6 * r), f32)
    top = np.empty((n_b, 3 * r + e + c), f32)
    _init_gates(h, gh, mid, wmid, bmid, top, wtop, btop, r)
    zero = np.zeros(3 * r, f32)
    a1 = np.empty((n_b, e), f32)
    a2 = np.empty((n_b, e), f32)
    ml = np.empty((n_b, 2 * n_z), f32)
    zz = np.empty((n_b, n_z), f32)
    b1 = np.empty((n_b, e), f32)
    pz = np.empty((n_b, e), f32)
    q = np.empty((n_b, c + 3 * r), f32)
    d1 = np.empty((n_b, c), f32)
    d2 = np.empty((n_b, c), f32)
    ch = np.empty((n_b, 4), f32)
    xr = np.empty((n_b, 8), f32)
    c1 = np.empty((n_b, e), f32)
    px = np.empty((n_b, e), f32)
    gi = np.empty((n_b, 3 * r), f32)
    pose = np.empty((n_b, 4))
    last = np.empty((n_b, 4), f32)
    for i in range(n_b):
        pose[i] = state0[:4]
        last[i] = state0[4:8]
    for t in range(n_t):
        # prior -> latent sample -> phi_z
        for i in range(n_b):
            for j in range(e):
                a1[i, j] = max(top[i, 3 * r + j], _ZERO)
        _matmul(a1, wp2, bp2, a2, True)
        _matmul(a2, wph, bph, ml, False)
        for i in range(n_b):
            for j in range(n_z):
                zz[i, j] = ml[i, j] + math.exp(0.5 * ml[i, n_z + j]) * noise[i, t, j]
        _matmul(zz, wz1, bz1, b1, True)
        _matmul(b1, wz2, bz2, pz, True)
        # decoder: change of pose; integrate; features of the new pose
        _matmul(pz, wq, bq, q, False)
        for i in range(n_b):
            for j in range(c):
                d1[i, j] = max(q[i, j] + top[i, 3 * r + e + j], _ZERO)
        _matmul(d1, wd2, bd2, d2, True)
        _matmul(d2, wdo, bdo, ch, False)
        for i in range(n_b):
            for k in range(4):
                v = ch[i, k] + keep * last[i, k]
                last[i, k] = v
                pose[i, k] += v
                xr[i, k] = v
            out[i, t, 0] = pose[i, 0]
            out[i, t, 1] = pose[i, 1]
            th = math.atan2(pose[i, 3], pose[i, 2])
            out[i, t, 2] = th + TWO_PI if th < 0.0 else th
            _ego_features(pose[i, 0], pose[i, 1], pose[i, 2], pose[i, 3], goal, obstacles, xr[i])
        # phi_x -> recurrence
        _matmul(xr, wx1, bx1, c1, True)
        _matmul(c1, wx2, bx2, px, True)
        _matmul(px, wgx, zero, gi, False)
        for i in range(n_b):
            for j in range(3 * r):
                gi[i, j] += q[i, c + j]
        _gru_stack(gi, gh, h, mid, wmid, bmid, top, wtop, btop, r)


@nb.njit(**_JIT)
def _encode(w, h, x):
    """Advance GRU states h (L, B, r) in place over observed raw features x (B, N, 8), with
    posterior-mean latents."""
    (wx1, bx1, wx2, bx2, wz1, bz1, wz2, bz2, _wp2, _bp2, _wph, _bph, _wd2, _bd2, _wdo, _bdo,
     _wq, _bq, wgx, bg1, wmid, bmid, _wtop, _btop, we1, wtop_enc, btop_enc, we2, be2, wem, bem, wzg,
     _residual) = w
    n_layers, n_b, r = h.shape
    e, c = wx2.shape[0], we2.shape[0]
    f32 = np.float32
    gh = np.empty((n_layers, n_b, 3 * r), f32)
    mid = np.empty((n_b, 6 * r), f32)
    top = np.empty((n_b, 3 * r + c), f32)
    _init_gates(h, gh, mid, wmid, bmid, top, wtop_enc, btop_enc, r)
    zero = np.zeros(max(c, 3 * r), f32)
    xt = np.empty((n_b, 8), f32)
    c1 = np.empty((n_b, e), f32)
    px = np.empty((n_b, e), f32)
    e1 = np.empty((n_b, c), f32)
    e2 = np.empty((n_b, c), f32)
    mu = np.empty((n_b, wem.shape[1]), f32)
    b1 = np.empty((n_b, e), f32)
    pz = np.empty((n_b, e), f32)
    gi = np.empty((n_b, 3 * r), f32)
    gz = np.empty((n_b, 3 * r), f32)
    for t in range(x.shape[1]):
        xt[:] = x[:, t]
        _matmul(xt, wx1, bx1, c1, True)
        _matmul(c1, wx2, bx2, px, True)
        _matmul(px, we1, zero[:c], e1, False)
        for i in range(n_b):
            for j in range(c):
                e1[i, j] = max(e1[i, j] + top[i, 3 * r + j], _ZERO)
        _matmul(e1, we2, be2, e2, True)
        _matmul(e2, wem, bem, mu, False)
        _matmul(mu, wz1, bz1, b1, True)
        _matmul(b1, wz2, bz2, pz, True)
        _matmul(px, wgx, bg1, gi, False)
        _matmul(pz, wzg, zero[: 3 * r], gz, False)
        for i in range(n_b):
            for j in range(3 * r):
                gi[i, j] += gz[i, j]
        _gru_stack(gi, gh, h, mid, wmid, bmid, top, wtop_enc, btop_enc, r)


# ----------------------------------------------------------------------------- engine


_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    """Worker threads for rollout chunks (the kernels release the GIL), made on first use."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1), thread_name_prefix="cocarry-vrnn")
    return _POOL


class FastVRNN:
    """The exported model. ``threads``: how many chunks a rollout of many candidates is split
    into, each run on its own thread (default: the number of CPUs); 1 runs serially."""

    def __init__(self, net: VRNN, threads: int | None = None) -> None:
        self.weights = export_weights(net)
        self.n_layers, self.hidden = net.config.rnn_layers, net.config.rnn_hidden
        self.z_dim = net.config.z_dim
        self.threads = max(1, threads or os.cpu_count() or 1)

    def zero_state(self, batch: int) -> np.ndarray:
        """Hidden states (L, batch, r) at zeros."""
        return np.zeros((self.n_layers, batch, self.hidden), F32)

    def advance(self, h: np.ndarray, x: np.ndarray) -> None:
        """Advance states h (L, B, r) in place over raw features x (B, N, 8) or (N, 8) shared
        by all B."""
        x = np.asarray(x, dtype=F32)
        if x.ndim == 2:
            x = np.broadcast_to(x, (h.shape[1], *x.shape))
        _encode(self.weights, h, np.ascontiguousarray(x))

    def rollout(self, h0: np.ndarray, state0: np.ndarray, goal: np.ndarray, obstacles: np.ndarray,
                noise: np.ndarray) -> np.ndarray:
        """Poses (n, N, 3) float32 of n = len(noise) candidates from one encoded state h0
        (L, r) and state0 = [x, y, cos, sin, last change (4)]; noise (n, N, z) standard
        normal."""
        noise = np.ascontiguousarray(noise, dtype=F32)
        out = np.empty((noise.shape[0], noise.shape[1], 3), F32)
        args = (self.weights, np.ascontiguousarray(h0, dtype=F32), np.asarray(state0, dtype=np.float64),
                np.asarray(goal, dtype=np.float64), np.ascontiguousarray(obstacles, dtype=np.float64).reshape(-1, 2),
                noise, out)
        n = noise.shape[0]
        chunks = min(self.threads, n // MIN_CHUNK) if n >= 2 * MIN_CHUNK else 1
        if chunks <= 1:
            _rollout_chunk(*args)
            return out
        w, h0, state0, goal, obstacles = args[:5]
        bounds = [(k * n // chunks, (k + 1) * n // chunks) for k in range(chunks)]
        jobs = [_pool().submit(_rollout_chunk, w, h0, state0, goal, obstacles, noise[lo:hi], out[lo:hi])
                for lo, hi in bounds]
        for job in jobs:
            job.result()
        return out
