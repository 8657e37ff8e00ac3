"""TransNet's per-lane value-iteration kernels on AVX-512: the class lookup as an in-register permute.

With per-lane classes (TransNet), each (cell, lane) has its own 45 kernels (A = 5 actions x 9 taps), the row of
its class in the (C, A, 9) table. ``cpu_kernels`` materialises them (``cell_kernels_blocked``, 1.9 MB at
B = 104, 10x10) and value iteration streams all of them from cache at every one of its K - 1 iterations: on a
Zen 4 core that forward took about twice as long as QMDP-Net's, whose 45 kernels are broadcast from registers.
With C <= 16 classes one column of the table (tap t of every class) fits one 512-bit register, and the kernels
of 16 lanes for tap t are ``vpermps(classes of the lanes, column t)``: one instruction on data in L1, no
per-lane kernel array at all. Measured in C on a Zen 4 core (B = 112, 10x10, K = 30): 0.49 ms per forward,
against 0.93 ms for the materialised kernels and 0.46 ms for QMDP-Net's broadcast (a gather, ``vgatherdps``,
instead of the permute: 5.3 ms).

The permute is an x86 intrinsic that numba does not expose, so the vector body of a 16-lane step is written in
LLVM IR (``numba.extending.intrinsic``) and the loops around it are ordinary numba kernels. It computes what
``cpu_kernels._vi5_lane_max`` / ``_vi5_lane_q`` / ``_vi5_step_taps`` compute, with the same operations in the
same order (the forward's multiply-adds contracted into the same FMA chain, the step-K taps as separate
multiplies and adds), so the same bits; ``tests/test_kernels.py`` checks it against them where the CPU has
AVX-512.

Used by ``value_iteration.fused_forward/backward`` when ``usable``: the host has AVX-512F (checked once; a
kernel that calls the intrinsic is compiled only when called, so other machines never compile it), A = 5,
C <= 16, at least 16 lanes, and ``$TRANSNET_AVX512`` is not "0" (set it to compare the two paths). Lanes are
taken 16 at a time; when B is not a multiple of 16 the last vector starts at B - 16 and overlaps the one before,
recomputing a few lanes to the same values.
"""

from __future__ import annotations

import os

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from transnet.models.cpu_kernels import _vi5_first, kernel

LANES = 16  # float32 lanes of one 512-bit vector
MAX_CLASSES = 16  # table columns held in one 512-bit register


def _host_has_avx512() -> bool:
    try:
        import llvmlite.binding as llvm

        return bool(llvm.get_host_cpu_features().get("avx512f"))
    except Exception:  # noqa: BLE001 - no feature query on this llvmlite/host: the portable kernels run
        return False


HOST_AVX512 = _host_has_avx512()


def usable(num_classes: int, num_actions: int, lanes: int) -> bool:
    """Whether ``vi_forward_perm``/``step_taps_perm`` can run here for these sizes."""
    return (HOST_AVX512 and os.environ.get("TRANSNET_AVX512", "1") != "0" and num_actions == 5
            and num_classes <= MAX_CLASSES and lanes >= LANES)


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


def _kernels(builder, idx, cols):
    """The 45 kernels of 16 lanes, in order a*9 + n: vpermps(idx, column) each."""
    perm = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V16F, [_V16F, _V16I]),
                                          "llvm.x86.avx512.permvar.sf.512")
    return [builder.call(perm, [_load(builder, _offset(builder, cols, 64 * t), _V16F), idx]) for t in range(45)]


def _q_values(builder, xs, reward, reward_stride, idx, cols):
    """Q(a) = R(a) + sum_n K(a, n) x_n for the 5 actions, as the FMA chain that ``kernel(contract=True)`` gives
    ``_vi5_lane_*`` (R first, then the taps in order)."""
    fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V16F, [_V16F, _V16F, _V16F]),
                                         "llvm.fma.v16f32")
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
