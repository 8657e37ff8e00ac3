"""TransNet's per-lane kernel lookups on AVX-512: value iteration and the belief filter by in-register permutes.

With per-lane classes (TransNet), each (cell, lane) has its own 45 value-iteration kernels (A = 5 actions x 9
taps), the row of its class in the (C, A, 9) table. ``cpu_kernels`` materialises them (``cell_kernels_blocked``,
1.9 MB at B = 104, 10x10) and value iteration streams all of them from cache at every one of its K - 1
iterations: on a Zen 4 core that forward took about twice as long as QMDP-Net's, whose 45 kernels are broadcast
from registers. With C <= 16 classes one column of the table (tap t of every class) fits one 512-bit register,
and the kernels of 16 lanes for tap t are ``vpermps(classes of the lanes, column t)``: one instruction on data in
L1, no per-lane kernel array at all. Measured in C on a Zen 4 core (B = 112, 10x10, K = 30): 0.49 ms per
forward, against 0.93 ms for the materialised kernels and 0.46 ms for QMDP-Net's broadcast (a gather,
``vgatherdps``, instead of the permute: 5.3 ms). The filter's weights are table[class, action, tap] per (cell,
lane), one of C*A <= 80 columns per tap: five registers, looked up with two two-register permutes
(``vpermi2ps``), one one-register permute and two selects instead of nine scalar gathers per lane.

The permutes are x86 intrinsics that numba does not expose, so the vector body of a 16-lane step is written in
LLVM IR (``numba.extending.intrinsic``) and the loops around it are ordinary numba kernels. They compute what
``cpu_kernels._vi5_lane_max`` / ``_vi5_lane_q`` / ``_vi5_step_taps`` / ``_filter_step_keep`` compute, with the same
operations in the same order (value iteration's multiply-adds contracted into the same FMA chain, step K's taps
and the filter's sums as separate multiplies and adds), so the same bits; ``tests/test_kernels.py`` checks it
against them where the CPU has AVX-512.

Used by ``value_iteration.fused_forward/backward`` when ``usable`` and by ``belief_filter`` when
``filter_usable``: the host has AVX-512F (checked once; a kernel that calls an intrinsic is compiled only when
called, so other machines never compile it), float32, A = 5 and C <= 16, at least 16 lanes, and
``$TRANSNET_AVX512`` is not "0" (set it to compare the two paths). Lanes are taken 16 at a time; when B is not a
multiple of 16 the last vector starts at B - 16 and overlaps the one before, recomputing a few lanes to the same
values (the filter's per-lane sums are masked there so that no lane is added twice).
"""

from __future__ import annotations

import os

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from transnet.models.cpu_kernels import _columns, _normalise_step, _vi5_first, kernel

LANES = 16  # float32 lanes of one 512-bit vector
MAX_CLASSES = 16  # table columns held in one 512-bit register


def _host_has_avx512() -> bool:
    try:
        import llvmlite.binding as llvm

        return bool(llvm.get_host_cpu_features().get("avx512f"))
    except Exception:  # noqa: BLE001 - no feature query on this llvmlite/host: the portable kernels run
        return False


HOST_AVX512 = _host_has_avx512()


def _enabled(dtype) -> bool:
    return HOST_AVX512 and os.environ.get("TRANSNET_AVX512", "1") != "0" and np.dtype(dtype) == np.float32


def usable(num_classes: int, num_actions: int, lanes: int, dtype=np.float32) -> bool:
    """Whether ``vi_forward_perm``/``step_taps_perm`` can run here for these sizes (float32 only: the vector
    bodies are written for 16 float32 lanes)."""
    return _enabled(dtype) and num_actions == 5 and num_classes <= MAX_CLASSES and lanes >= LANES


def table_columns(table: np.ndarray) -> np.ndarray:
    """table (C, 5, 9) -> (45, 16) float32 C-contiguous: column a*9 + n holds tap n of action a for each class
    (classes C..15 zero, never selected)."""
    num_classes = table.shape[0]
    cols = np.zeros((table.shape[1] * 9, MAX_CLASSES), table.dtype)
    cols[:, :num_classes] = table.reshape(num_classes, -1).T
    return cols


# --- the 16-lane vector bodies, in LLVM IR ----------------------------------------------------------------------

_F32 = ir.FloatType()
_V16F = ir.VectorType(_F32, LANES)
_V16I = ir.VectorType(ir.IntType(32), LANES)
_V16B = ir.VectorType(ir.IntType(8), LANES)
_HALVES = (ir.Constant(ir.VectorType(ir.IntType(32), 8), list(range(8))),
           ir.Constant(ir.VectorType(ir.IntType(32), 8), list(range(8, 16))))  # lanes 0-7, 8-15
_I64 = ir.IntType(64)


def _load(builder, addr, ty):
    return builder.load(builder.inttoptr(addr, ir.PointerType(ty)), align=4, typ=ty)


def _store(builder, value, addr):
    builder.store(value, builder.inttoptr(addr, ir.PointerType(value.type)), align=1)


def _offset(builder, addr, nbytes):
    return builder.add(addr, ir.Constant(_I64, nbytes))


def _declare(builder, name, result, *params):
    """The LLVM intrinsic ``name`` (result and parameter types), declared once per module."""
    return cgutils.get_or_insert_function(builder.module, ir.FunctionType(result, list(params)), name)


def _permvar(builder):
    """``vpermps`` zmm: result[i] = table[idx[i] & 15], called as (table, idx)."""
    return _declare(builder, "llvm.x86.avx512.permvar.sf.512", _V16F, _V16F, _V16I)


def _kernels(builder, idx, cols):
    """The 45 kernels of 16 lanes, in order a*9 + n: vpermps(idx, column) each."""
    perm = _permvar(builder)
    return [builder.call(perm, [_load(builder, _offset(builder, cols, 64 * t), _V16F), idx]) for t in range(45)]


def _q_values(builder, xs, reward, reward_stride, idx, cols):
    """Q(a) = R(a) + sum_n K(a, n) x_n for the 5 actions, as the FMA chain that ``kernel(contract=True)`` gives
    ``_vi5_lane_*`` (R first, then the taps in order)."""
    fma = _declare(builder, "llvm.fma.v16f32", _V16F, _V16F, _V16F, _V16F)
    x = [_load(builder, addr, _V16F) for addr in xs]
    kern = _kernels(builder, _load(builder, idx, _V16I), cols)
    qs = []
    for a in range(5):
        acc = _load(builder, builder.add(reward, builder.mul(reward_stride, ir.Constant(_I64, a))), _V16F)
        for n in range(9):
            acc = builder.call(fma, [kern[a * 9 + n], x[n], acc])
        qs.append(acc)
    return qs


def _unpack(builder, args):
    """(the 9 neighbour-row addresses of the UniTuple first argument, the other arguments)"""
    return [builder.extract_value(args[0], n) for n in range(9)], args[1:]


@intrinsic
def _q16_max(typingctx, xs, reward, reward_stride, idx, cols, dst, arg):
    """V = max_a Q(a) of 16 lanes into dst (16 float32) and its first argmax into arg (16 int8); NaN wins, as in
    ``cpu_kernels._first_max5``. All pointers are addresses (uint64), reward_stride the bytes between actions."""
    sig = types.void(xs, reward, reward_stride, idx, cols, dst, arg)

    def codegen(context, builder, signature, args):
        xs_, (reward_, stride_, idx_, cols_, dst_, arg_) = _unpack(builder, args)
        qs = _q_values(builder, xs_, reward_, stride_, idx_, cols_)
        m, i = qs[0], ir.Constant(_V16B, [0] * LANES)
        for a in range(1, 5):
            take = builder.or_(builder.fcmp_ordered(">", qs[a], m), builder.fcmp_unordered("uno", qs[a], qs[a]))
            m = builder.select(take, qs[a], m)
            i = builder.select(take, ir.Constant(_V16B, [a] * LANES), i)
        _store(builder, m, dst_)
        _store(builder, i, arg_)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _q16_all(typingctx, xs, reward, reward_stride, idx, cols, out, out_stride):
    """Q(a) of 16 lanes for the 5 actions into out + a * out_stride (addresses and bytes)."""
    sig = types.void(xs, reward, reward_stride, idx, cols, out, out_stride)

    def codegen(context, builder, signature, args):
        xs_, (reward_, stride_, idx_, cols_, out_, out_stride_) = _unpack(builder, args)
        for a, q in enumerate(_q_values(builder, xs_, reward_, stride_, idx_, cols_)):
            _store(builder, q, builder.add(out_, builder.mul(out_stride_, ir.Constant(_I64, a))))
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _taps16(typingctx, grad, grad_stride, idx, cols, lo, hi):
    """taps(n) = sum_a K(a, n) dQ(a) of 16 lanes, as ``cpu_kernels._vi5_step_taps`` sums them (products added in
    action order, no FMA); lanes 0-7 of tap n into lo + 32 n, lanes 8-15 into hi + 32 n (two lane blocks of 8)."""
    sig = types.void(grad, grad_stride, idx, cols, lo, hi)

    def codegen(context, builder, signature, args):
        grad_, stride_, idx_, cols_, lo_, hi_ = args
        g = [_load(builder, builder.add(grad_, builder.mul(stride_, ir.Constant(_I64, a))), _V16F) for a in range(5)]
        kern = _kernels(builder, _load(builder, idx_, _V16I), cols_)
        undef = ir.Constant(_V16F, ir.Undefined)
        for n in range(9):
            acc = builder.fmul(kern[n], g[0])
            for a in range(1, 5):
                acc = builder.fadd(acc, builder.fmul(kern[a * 9 + n], g[a]))
            for half, base in zip(_HALVES, (lo_, hi_)):
                _store(builder, builder.shuffle_vector(acc, undef, half), _offset(builder, base, 32 * n))
        return context.get_dummy_value()

    return sig, codegen


# --- the loops ----------------------------------------------------------------------------------------------------


@kernel
def _iteration(src, nbt, reward, cols, cls, dst, arg, q_out, last):  # pragma: no cover - compiled
    """One iteration of ``vi_forward_perm`` over all cells, 16 lanes at a time: V_it and its first argmax into
    dst/arg, or with ``last`` Q_K into q_out (A, P, B)."""
    cells, batch = reward.shape[1], reward.shape[2]
    u4 = np.uint64(4)
    src0, reward0, cls0, cols0 = (np.uint64(src.ctypes.data), np.uint64(reward.ctypes.data),
                                  np.uint64(cls.ctypes.data), np.uint64(cols.ctypes.data))
    dst0, arg0, q0 = np.uint64(dst.ctypes.data), np.uint64(arg.ctypes.data), np.uint64(q_out.ctypes.data)
    plane = np.uint64(cells * batch * 4)  # bytes between the actions of reward and q_out
    for p in range(cells):
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = (nbt[p, 0] * batch, nbt[p, 1] * batch, nbt[p, 2] * batch,
                                              nbt[p, 3] * batch, nbt[p, 4] * batch, nbt[p, 5] * batch,
                                              nbt[p, 6] * batch, nbt[p, 7] * batch, nbt[p, 8] * batch)
        for start in range(0, batch, 16):
            s = min(start, batch - 16)  # the last vector may overlap the one before (the same values again)
            xs = (src0 + np.uint64(r0 + s) * u4, src0 + np.uint64(r1 + s) * u4, src0 + np.uint64(r2 + s) * u4,
                  src0 + np.uint64(r3 + s) * u4, src0 + np.uint64(r4 + s) * u4, src0 + np.uint64(r5 + s) * u4,
                  src0 + np.uint64(r6 + s) * u4, src0 + np.uint64(r7 + s) * u4, src0 + np.uint64(r8 + s) * u4)
            cell = np.uint64(p * batch + s)
            if last:
                _q16_all(xs, reward0 + cell * u4, plane, cls0 + cell * u4, cols0, q0 + cell * u4, plane)
            else:
                _q16_max(xs, reward0 + cell * u4, plane, cls0 + cell * u4, cols0, dst0 + cell * u4, arg0 + cell)


@kernel
def vi_forward_perm(reward, cols, cls, nb, k, values, best, q_out):  # pragma: no cover - compiled
    """``cpu_kernels.vi_forward`` for A = 5 with per-lane classes, the kernels looked up in ``cols`` (45, 16)
    (``table_columns``) by ``cls`` (P, B) int32 instead of read from ``cell_kernels_blocked``'s array. K >= 2,
    B >= 16; the other arguments as there."""
    nvals, nbest = values.shape[0], best.shape[0]
    nbt = np.ascontiguousarray(nb.T)  # (P, 9)
    _vi5_first(reward, values[1 % nvals], best[0])  # V_0 = 0: Q_1 = R
    for it in range(2, k + 1):
        src = values[(it - 1) % nvals]
        last = it == k
        _iteration(src, nbt, reward, cols, cls, values[it % nvals], best[(it - 1) % nbest], q_out, last)


@kernel
def step_taps_perm(grad_q, cols, cls, taps):  # pragma: no cover - compiled
    """``cpu_kernels._vi5_step_taps`` with the kernels looked up as in ``vi_forward_perm``: grad_q (5, P, B),
    taps flat (P+1) x B/8 x 9 x 8 (lane blocks of 8; cell P untouched). B >= 16, a multiple of 8."""
    cells, batch = grad_q.shape[1], grad_q.shape[2]
    blocks = batch // 8
    u4 = np.uint64(4)
    grad0, cls0, cols0, taps0 = (np.uint64(grad_q.ctypes.data), np.uint64(cls.ctypes.data),
                                 np.uint64(cols.ctypes.data), np.uint64(taps.ctypes.data))
    plane = np.uint64(cells * batch * 4)
    for p in range(cells):
        for start in range(0, batch, 16):
            s = min(start, batch - 16)
            cell = np.uint64(p * batch + s)
            block = np.uint64((p * blocks + s // 8) * 72)  # lanes s..s+7; s+8..s+15 are the next block
            _taps16(grad0 + cell * u4, plane, cls0 + cell * u4, cols0, taps0 + block * u4,
                    taps0 + (block + np.uint64(72)) * u4)


# --- the belief filter's forward --------------------------------------------------------------------------------

FILTER_COLUMNS = 80  # C*A table columns in five 512-bit registers per tap (16 classes x 5 actions)


def filter_usable(num_columns: int, batch: int, dtype=np.float32) -> bool:
    """Whether ``filter_forward_perm`` can run here: a kept several-class forward with C*A <= 80, B >= 16, float32."""
    return _enabled(dtype) and num_columns <= FILTER_COLUMNS and batch >= LANES


def filter_columns(flat: np.ndarray) -> np.ndarray:
    """flat (9, C*A) -> (9, 80) C-contiguous, the columns past C*A zero (never selected)."""
    out = np.zeros((9, FILTER_COLUMNS), flat.dtype)
    out[:, :flat.shape[1]] = flat
    return out


@intrinsic
def _filter16(typingctx, xs, idxs, tabs, z, pred, cur, total, w, w_stride, fresh):
    """One filter step for 16 lanes of a cell, as ``cpu_kernels._filter_step_keep`` computes it: the weights
    k_n = tabs[n, col_n] (col_n the 16 lanes' columns at idxs[n], < 80) from three permutes over the tap's five
    registers, stored at w + n * w_stride; pred = ((0 + k_0 x_0) + k_1 x_1) + ... (no FMA), cur = pred * z, and
    total (16 float64) += cur for the lanes from ``fresh`` on (those before it were counted by the vector before,
    which this one overlaps)."""
    sig = types.void(xs, idxs, tabs, z, pred, cur, total, w, w_stride, fresh)

    def codegen(context, builder, signature, args):
        xs_, idxs_, tabs_, z_, pred_, cur_, total_, w_, w_stride_, fresh_ = args
        perm = _permvar(builder)
        perm2 = _declare(builder, "llvm.x86.avx512.vpermi2var.ps.512", _V16F, _V16F, _V16I, _V16F)  # 32 entries
        acc = ir.Constant(_V16F, [0.0] * LANES)
        for n in range(9):
            x = _load(builder, builder.extract_value(xs_, n), _V16F)
            idx = _load(builder, builder.extract_value(idxs_, n), _V16I)
            regs = [_load(builder, _offset(builder, tabs_, 320 * n + 64 * j), _V16F) for j in range(5)]
            low = builder.call(perm2, [regs[0], idx, regs[1]])  # columns 0-31
            mid = builder.call(perm2, [regs[2], idx, regs[3]])  # 32-63 (the index's bits 0-4)
            high = builder.call(perm, [regs[4], idx])  # 64-79 (bits 0-3)
            k = builder.select(builder.icmp_unsigned(">=", idx, ir.Constant(_V16I, [32] * LANES)), mid, low)
            k = builder.select(builder.icmp_unsigned(">=", idx, ir.Constant(_V16I, [64] * LANES)), high, k)
            _store(builder, k, builder.add(w_, builder.mul(w_stride_, ir.Constant(_I64, n))))
            acc = builder.fadd(acc, builder.fmul(k, x))
        _store(builder, acc, pred_)
        u = builder.fmul(acc, _load(builder, z_, _V16F))
        _store(builder, u, cur_)
        v16d = ir.VectorType(ir.DoubleType(), LANES)
        before = _load(builder, total_, v16d)
        after = builder.fadd(before, builder.fpext(u, v16d))
        lane = ir.Constant(ir.VectorType(_I64, LANES), list(range(LANES)))
        fresh_v = builder.shuffle_vector(
            builder.insert_element(ir.Constant(ir.VectorType(_I64, LANES), ir.Undefined), fresh_,
                                   ir.Constant(ir.IntType(32), 0)),
            ir.Constant(ir.VectorType(_I64, LANES), ir.Undefined), ir.Constant(_V16I, [0] * LANES))
        _store(builder, builder.select(builder.icmp_unsigned(">=", lane, fresh_v), after, before), total_)
        return context.get_dummy_value()

    return sig, codegen


@kernel
def _filter_step_perm(tabs, col, nbt, exact, prev, z_t, pred_t, cur, total, w_t):  # pragma: no cover - compiled
    """``cpu_kernels._filter_step_keep`` 16 lanes at a time with ``_filter16``: the same weights into w_t (P, 9, B),
    the same sums in the same order (total per lane over the cells in turn): the same bits."""
    cells, batch = z_t.shape
    for b in range(batch):
        total[b] = 0
    u4, u8 = np.uint64(4), np.uint64(8)
    prev0, col0, tabs0, z0 = (np.uint64(prev.ctypes.data), np.uint64(col.ctypes.data), np.uint64(tabs.ctypes.data),
                              np.uint64(z_t.ctypes.data))
    pred0, cur0, total0, w0 = (np.uint64(pred_t.ctypes.data), np.uint64(cur.ctypes.data),
                               np.uint64(total.ctypes.data), np.uint64(w_t.ctypes.data))
    row = np.uint64(batch * 4)  # bytes between w_t's taps
    for p in range(cells):
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = (nbt[p, 0] * batch, nbt[p, 1] * batch, nbt[p, 2] * batch,
                                              nbt[p, 3] * batch, nbt[p, 4] * batch, nbt[p, 5] * batch,
                                              nbt[p, 6] * batch, nbt[p, 7] * batch, nbt[p, 8] * batch)
        own = p * batch
        for start in range(0, batch, 16):
            s = min(start, batch - 16)
            xs = (prev0 + np.uint64(r0 + s) * u4, prev0 + np.uint64(r1 + s) * u4, prev0 + np.uint64(r2 + s) * u4,
                  prev0 + np.uint64(r3 + s) * u4, prev0 + np.uint64(r4 + s) * u4, prev0 + np.uint64(r5 + s) * u4,
                  prev0 + np.uint64(r6 + s) * u4, prev0 + np.uint64(r7 + s) * u4, prev0 + np.uint64(r8 + s) * u4)
            if exact:  # each tap's column is its source cell's
                idxs = (col0 + np.uint64(r0 + s) * u4, col0 + np.uint64(r1 + s) * u4, col0 + np.uint64(r2 + s) * u4,
                        col0 + np.uint64(r3 + s) * u4, col0 + np.uint64(r4 + s) * u4, col0 + np.uint64(r5 + s) * u4,
                        col0 + np.uint64(r6 + s) * u4, col0 + np.uint64(r7 + s) * u4, col0 + np.uint64(r8 + s) * u4)
            else:  # the cell's own
                c = col0 + np.uint64(own + s) * u4
                idxs = (c, c, c, c, c, c, c, c, c)
            cell = np.uint64(own + s)
            _filter16(xs, idxs, tabs0, z0 + cell * u4, pred0 + cell * u4, cur0 + cell * u4,
                      total0 + np.uint64(s) * u8, w0 + np.uint64(p * 9 * batch + s) * u4, row, np.int64(start - s))


@kernel
def filter_forward_perm(tabs, num_actions, classes, nb, actions, z_obs, beliefs, exact, pred, sums,
                        wts):  # pragma: no cover - compiled
    """``cpu_kernels.filter_forward`` with several classes and the weights kept (wts (T, P, 9, B)), the weights
    looked up in ``tabs`` (``filter_columns``) by permutes. B >= 16; the other arguments as there."""
    steps = actions.shape[0]
    cells, batch = z_obs.shape[1], z_obs.shape[2]
    total = np.empty(batch, np.float64)
    col = np.empty((cells + 1, batch), np.uint32)
    nbt = np.ascontiguousarray(nb.T)  # (P, 9)
    for t in range(steps):
        _columns(classes, actions[t], num_actions, col)
        _filter_step_perm(tabs, col, nbt, exact, beliefs[t], z_obs[t], pred[t], beliefs[t + 1], total, wts[t])
        _normalise_step(beliefs[t + 1], cells, total, sums[t])
