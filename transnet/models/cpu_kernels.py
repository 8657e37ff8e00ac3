"""Fused CPU kernels (numba): value iteration, the belief filter and distinct input patches.

Each computes the same function (and gradient) as a tensor-op path elsewhere in ``transnet.models``,
which stays the reference and the CUDA path; ``backend`` picks one. They exist because at our sizes
(10x10 grids, batch 100) a CPU training step is dominated by the overhead of many small tensor ops and
their autograd nodes, not by arithmetic: fused, a training step takes about half the time
(``benchmarks/bench_models.py --kernels both``).

* ``vi_forward``/``vi_backward``/``cell_kernels``: ``value_iteration`` (its docstring has the maths and
  the summation-by-parts backward). Per iteration one pass over the cells instead of 6-10 ops.
* ``filter_forward``/``filter_backward``: ``belief_filter.filter_beliefs`` over a BPTT block.
* ``gather_observations``/``policy_forward`` and their backwards: the observation weighting Z_t before the filter
  (read from a table over the block's distinct observations and patches) and the policy's Q-belief sum after it
  (``belief_filter.filter_and_act``, the training forward).
* ``distinct_patch_rows``: ``patches.distinct_patches`` with a hash table instead of a sort.
* ``gather_columns``/``scatter_add_columns``: ``patches.gather_columns`` (f_R and f_Z of the distinct patches
  gathered back to every cell) and its backward.

Layout is cell-major: (..., P, B) with the batch lane b innermost, so LLVM vectorises every lane loop;
those loops have no branches (a fused loop with the max inside does not vectorise and is ~10x slower).
Out-of-grid taps read a zero row P; ``nb`` (9, P) int64 is ``transition.neighbour_index`` (P = outside).
In value iteration TransNet's per-cell kernels are materialised (``cell_kernels_blocked``, lane-blocked
(P, B/8, A*9, 8), or ``cell_kernels`` (P, A, 9, 1) when the whole batch has one map) and streamed in cell order, since each is used K times:
gathering a lane's kernel from the small table inside the loop is ~3x slower. With A = 5 (both networks)
one pass over a cell's lanes computes all five actions from the same nine loaded neighbour values and
keeps the max and first argmax in registers (``_vi5_*``); other A take a pass per action, then the max.
Hot loops index their arrays in full with each cell's rows hoisted, inside one kernel call per iteration
(or filter step) whose arrays are arguments: a helper call per cell with row views cost ~500 cycles per
cell in view set-up and reference counting, and lane loops over local arrays (not ``noalias``) carried
run-time overlap tests, each about as much as the arithmetic of 100 lanes. The filter uses each weight
once, so it gathers them from the table instead (materialising them only adds memory traffic, ~90 MB a
step on the Hospital map); in training its forward keeps what it gathered, for the backward's tap loop.
Indices loaded from memory (classes, columns, actions, patch and observation indices) are used as unsigned
integers in hot loops: as signed ones each lookup carries numba's negative-index wraparound code (~4
instructions, as many as the lookup's own), e.g. the TransNet filter's backward 0.95 -> 0.69 ms.

Determinism: sequential loops compiled without fast-math (value iteration's A = 5 forward with one exception,
``contract``: a multiply and the add after it may become one FMA), so the same inputs give the same bits on
a given machine. Sums run in a fixed order, not the tensor path's (GEMMs, pairwise sums): the two agree to
rounding, not bitwise. Ties go to the first maximal action (``torch.max(dim)``); a NaN Q value
propagates to V (``torch.amax``).
"""

from __future__ import annotations

import numpy as np
from numba import njit as _numba_njit
from numba.core import config as _numba_config


def _with_noalias(flags):
    flags.noalias = True
    return flags


def _compile_with_slp(compile_):
    """``_FunctionCompiler.compile`` with numba's SLP vectoriser on for this compilation only (see ``kernel``)."""

    def compile_slp(args, return_type):
        before = _numba_config.SLP_VECTORIZE
        _numba_config.SLP_VECTORIZE = 1  # read by numba's pass builders during this compilation
        try:
            return compile_(args, return_type)
        finally:
            _numba_config.SLP_VECTORIZE = before

    return compile_slp


def kernel(func=None, *, cache: bool = True, contract: bool = False, slp: bool = False):
    """``numba.njit(cache=True, nogil=True)``, and LLVM ``noalias`` on the function's array arguments.

    Without ``noalias`` LLVM must assume that any two array arguments may overlap, so before each vectorised
    lane loop it tests every written row against every row read (~100 pointer pairs in a value-iteration cell
    with per-lane kernels: a few hundred instructions per cell, as many as the loop itself). With it the
    tests go: TransNet's value iteration forward ~1.5x faster, its backward and the filter's ~1.2x (same
    bits). The contract, which every caller in this package keeps (the kernels are only called from
    ``transnet.models``): an array a kernel writes never overlaps another array argument of the same call
    (distinct rows of one array are fine). numba exposes ``noalias`` as a compiler flag, not as an ``njit``
    option, so it is set through the dispatcher's flag hook; without that hook (another numba) the kernels are
    compiled as plain ``njit``, correct and slower (``tests/test_kernels.py`` checks that the flag is set).

    ``contract=True`` lets LLVM fuse a multiply and the add that follows it into one FMA (LLVM's ``contract``
    fast-math flag, nothing else: no reassociation, NaN and infinity semantics kept). Only for value iteration's
    forward sums, where it saves ~15 % (one instruction instead of two per kernel tap); it changes the last bits
    (one rounding instead of two), deterministically on a given machine.

    ``slp=True`` compiles the kernel with LLVM's SLP vectoriser, which numba leaves off by default (numba PR
    #8852, after miscompilations reported against it). It packs straight-line operations on adjacent elements
    into vector ones: in ``_lane_table_gradient`` each lane adds into the nine adjacent taps of a table row, nine
    scalar read-modify-writes that become vector ones. Elementwise, so the same operations in the same order:
    the same bits (``test_kernels`` checks that the kernel is vectorised and matches the one compiled without it
    bit for bit). Only where it was measured to help: on for every kernel (``NUMBA_SLP_VECTORIZE=1``, Zen 1) it
    gained nothing per epoch. Set for the kernel's own compilation only (its callers and callees keep numba's
    default); where the compiler hook is missing (another numba) the kernel compiles without it.
    """
    if func is None:  # @kernel(contract=True)
        return lambda f: kernel(f, cache=cache, contract=contract, slp=slp)
    options = {"fastmath": {"contract"}} if contract else {}
    dispatcher = _numba_njit(cache=cache, nogil=True, **options)(func)
    compiler = getattr(dispatcher, "_compiler", None)
    if compiler is not None and hasattr(compiler, "_customize_flags"):
        compiler._customize_flags = _with_noalias
    if slp and compiler is not None and hasattr(compiler, "compile") and hasattr(_numba_config, "SLP_VECTORIZE"):
        compiler.compile = _compile_with_slp(compiler.compile)
    return dispatcher


@kernel
def cell_kernels(table, classes):  # pragma: no cover - compiled
    """table (C, A, 9), classes (P, L) -> (P, A, 9, L): the kernel each cell uses for each action (L = B, or 1
    when every lane has the same map). Cell first, so that a pass over the cells streams it in order."""
    num_actions = table.shape[1]
    cells, batch = classes.shape
    kern = np.empty((cells, num_actions, 9, batch), table.dtype)
    for p in range(cells):
        cls, out = classes[p], kern[p]
        for b in range(batch):  # lane outer: one contiguous (A, 9) block of the table per lane (2x faster than
            src = table[cls[b]]  # gathering each (a, n) entry across the lanes)
            for a in range(num_actions):
                for n in range(9):
                    out[a, n, b] = src[a, n]
    return kern


@kernel
def cell_kernels_blocked(table, classes):  # pragma: no cover - compiled
    """table (C, A, 9), classes (P, B) with B a multiple of 8 -> (P, B // 8, A*9, 8): the kernel each cell uses
    for each action, lane-blocked. Entry [p, j, a*9 + n, l] is lane 8j + l's kernel for action a, tap n, so the
    45 kernels of one vector of 8 lanes are one contiguous 1,440-byte block, at constant offsets from one
    pointer (value iteration's per-lane loop, ``_vi5_lane_*``). Filled a lane at a time: its class's 45
    contiguous table entries written at a stride of 8 into the block. On a Zen 4 core 0.21 against 0.42 ms (median,
    B = 104, 10x10, 16 classes) for one (action, tap) row of the transposed table at a time with eight lookups
    each, which had been 5-10 % the faster on Zen 1 (be3d048). The same copies, so the same bits."""
    num_actions = table.shape[1]
    cells, batch = classes.shape
    if batch % 8 != 0:
        raise ValueError("cell_kernels_blocked: the lanes must be padded to a multiple of 8 (value_iteration does)")
    blocks = batch // 8
    taps = num_actions * 9
    flat = table.reshape(table.shape[0], taps)  # (C, A*9)
    kern = np.empty((cells, blocks, taps, 8), table.dtype)
    for p in range(cells):
        cls = classes[p]
        for j in range(blocks):
            out = kern[p, j]
            for l in range(8):
                src = flat[np.uint64(cls[8 * j + l])]  # unsigned: no negative-index wraparound code
                for t in range(taps):
                    out[t, l] = src[t]
    return kern


@kernel
def _vi_forward5(reward, kern, nb, k, values, best, q_out):  # pragma: no cover - compiled
    """``vi_forward`` for A = 5 (both networks): per cell one pass over the lanes computes the 5 actions' Q
    from the same 9 neighbour values and keeps their max and first argmax in registers, instead of a pass
    per action and a pass for the max. Same sums in the same order as ``_vi_forward_any``; compiled with FMA
    contraction (``kernel(contract=True)``), so not the same bits: they agree to rounding.
    ``best`` needs at least one row (a scratch row when not kept).

    One kernel call per iteration (``_vi5_*``), which indexes its arrays in full with each cell's rows hoisted:
    the earlier helper call per cell, with a row view per neighbour, cost ~500 cycles per cell and iteration
    in view set-up and reference counting, about as much as the arithmetic of 100 lanes; and as arguments of
    their own call the iteration's source and destination rows are ``noalias``, so the lane loops need no
    run-time overlap tests.
    """
    cells, batch = reward.shape[1], reward.shape[2]
    nvals, nbest = values.shape[0], best.shape[0]
    per_lane = kern.shape[3] > 1
    nbt = np.ascontiguousarray(nb.T)  # (P, 9)
    if k == 1:
        for a in range(5):
            for p in range(cells):
                for b in range(batch):
                    q_out[a, p, b] = reward[a, p, b]
        return
    _vi5_first(reward, values[1 % nvals], best[0])  # V_0 = 0: Q_1 = R
    for it in range(2, k + 1):
        src = values[(it - 1) % nvals]
        if it == k:
            if per_lane:
                _vi5_lane_q(src, nbt, reward, kern, q_out)
            else:
                _vi5_shared_q(src, nbt, reward, kern, q_out)
        elif per_lane:
            _vi5_lane_max(src, nbt, reward, kern, values[it % nvals], best[(it - 1) % nbest])
        else:
            _vi5_shared_max(src, nbt, reward, kern, values[it % nvals], best[(it - 1) % nbest])


@kernel
def _first_max5(q0, q1, q2, q3, q4):  # pragma: no cover - compiled
    """(max, first argmax as int8) of five Q values: strictly greater keeps the first maximum; NaN wins
    (``torch.max(dim)``/``torch.amax``). Scalar, so LLVM inlines it into the callers' vectorised lane loops."""
    m, i = q0, np.int8(0)
    t = (q1 > m) | (q1 != q1)
    m = q1 if t else m
    i = np.int8(1) if t else i
    t = (q2 > m) | (q2 != q2)
    m = q2 if t else m
    i = np.int8(2) if t else i
    t = (q3 > m) | (q3 != q3)
    m = q3 if t else m
    i = np.int8(3) if t else i
    t = (q4 > m) | (q4 != q4)
    m = q4 if t else m
    i = np.int8(4) if t else i
    return m, i


@kernel
def _vi5_first(reward, dst, arg):  # pragma: no cover - compiled
    """V_1 = max_a R and its first argmax (dst (P+1, B), arg (P, B))."""
    cells, batch = reward.shape[1], reward.shape[2]
    for p in range(cells):
        for b in range(batch):
            q0, q1, q2, q3, q4 = reward[0, p, b], reward[1, p, b], reward[2, p, b], reward[3, p, b], reward[4, p, b]
            m, i = _first_max5(q0, q1, q2, q3, q4)
            dst[p, b] = m
            arg[p, b] = i


@kernel(contract=True)
def _vi5_shared_max(src, nbt, reward, kern, dst, arg):  # pragma: no cover - compiled
    """One iteration of ``_vi_forward5`` over all cells: V_it and its first maximal action, kernels shared by the lanes (kern (P or 1, A, 9, 1))."""
    cells, batch = reward.shape[1], reward.shape[2]
    per_cell = kern.shape[0] > 1
    for p in range(cells):
        n0, n1, n2, n3, n4, n5, n6, n7, n8 = (nbt[p, 0], nbt[p, 1], nbt[p, 2], nbt[p, 3], nbt[p, 4], nbt[p, 5],
                                              nbt[p, 6], nbt[p, 7], nbt[p, 8])
        c = p if per_cell else 0
        k00, k01, k02, k03, k04, k05, k06, k07, k08 = (kern[c, 0, 0, 0], kern[c, 0, 1, 0], kern[c, 0, 2, 0], kern[c, 0, 3, 0], kern[c, 0, 4, 0], kern[c, 0, 5, 0], kern[c, 0, 6, 0], kern[c, 0, 7, 0], kern[c, 0, 8, 0])
        k10, k11, k12, k13, k14, k15, k16, k17, k18 = (kern[c, 1, 0, 0], kern[c, 1, 1, 0], kern[c, 1, 2, 0], kern[c, 1, 3, 0], kern[c, 1, 4, 0], kern[c, 1, 5, 0], kern[c, 1, 6, 0], kern[c, 1, 7, 0], kern[c, 1, 8, 0])
        k20, k21, k22, k23, k24, k25, k26, k27, k28 = (kern[c, 2, 0, 0], kern[c, 2, 1, 0], kern[c, 2, 2, 0], kern[c, 2, 3, 0], kern[c, 2, 4, 0], kern[c, 2, 5, 0], kern[c, 2, 6, 0], kern[c, 2, 7, 0], kern[c, 2, 8, 0])
        k30, k31, k32, k33, k34, k35, k36, k37, k38 = (kern[c, 3, 0, 0], kern[c, 3, 1, 0], kern[c, 3, 2, 0], kern[c, 3, 3, 0], kern[c, 3, 4, 0], kern[c, 3, 5, 0], kern[c, 3, 6, 0], kern[c, 3, 7, 0], kern[c, 3, 8, 0])
        k40, k41, k42, k43, k44, k45, k46, k47, k48 = (kern[c, 4, 0, 0], kern[c, 4, 1, 0], kern[c, 4, 2, 0], kern[c, 4, 3, 0], kern[c, 4, 4, 0], kern[c, 4, 5, 0], kern[c, 4, 6, 0], kern[c, 4, 7, 0], kern[c, 4, 8, 0])
        for b in range(batch):
            x0, x1, x2, x3, x4, x5, x6, x7, x8 = (src[n0, b], src[n1, b], src[n2, b], src[n3, b], src[n4, b], src[n5, b],
                                                  src[n6, b], src[n7, b], src[n8, b])
            q0 = reward[0, p, b] + k00 * x0 + k01 * x1 + k02 * x2 + k03 * x3 + k04 * x4 + k05 * x5 + k06 * x6 + k07 * x7 + k08 * x8
            q1 = reward[1, p, b] + k10 * x0 + k11 * x1 + k12 * x2 + k13 * x3 + k14 * x4 + k15 * x5 + k16 * x6 + k17 * x7 + k18 * x8
            q2 = reward[2, p, b] + k20 * x0 + k21 * x1 + k22 * x2 + k23 * x3 + k24 * x4 + k25 * x5 + k26 * x6 + k27 * x7 + k28 * x8
            q3 = reward[3, p, b] + k30 * x0 + k31 * x1 + k32 * x2 + k33 * x3 + k34 * x4 + k35 * x5 + k36 * x6 + k37 * x7 + k38 * x8
            q4 = reward[4, p, b] + k40 * x0 + k41 * x1 + k42 * x2 + k43 * x3 + k44 * x4 + k45 * x5 + k46 * x6 + k47 * x7 + k48 * x8
            m, i = _first_max5(q0, q1, q2, q3, q4)
            dst[p, b] = m
            arg[p, b] = i


@kernel(contract=True)
def _vi5_shared_q(src, nbt, reward, kern, q_out):  # pragma: no cover - compiled
    """One iteration of ``_vi_forward5`` over all cells: Q_K, kernels shared by the lanes (kern (P or 1, A, 9, 1))."""
    cells, batch = reward.shape[1], reward.shape[2]
    per_cell = kern.shape[0] > 1
    for p in range(cells):
        n0, n1, n2, n3, n4, n5, n6, n7, n8 = (nbt[p, 0], nbt[p, 1], nbt[p, 2], nbt[p, 3], nbt[p, 4], nbt[p, 5],
                                              nbt[p, 6], nbt[p, 7], nbt[p, 8])
        c = p if per_cell else 0
        k00, k01, k02, k03, k04, k05, k06, k07, k08 = (kern[c, 0, 0, 0], kern[c, 0, 1, 0], kern[c, 0, 2, 0], kern[c, 0, 3, 0], kern[c, 0, 4, 0], kern[c, 0, 5, 0], kern[c, 0, 6, 0], kern[c, 0, 7, 0], kern[c, 0, 8, 0])
        k10, k11, k12, k13, k14, k15, k16, k17, k18 = (kern[c, 1, 0, 0], kern[c, 1, 1, 0], kern[c, 1, 2, 0], kern[c, 1, 3, 0], kern[c, 1, 4, 0], kern[c, 1, 5, 0], kern[c, 1, 6, 0], kern[c, 1, 7, 0], kern[c, 1, 8, 0])
        k20, k21, k22, k23, k24, k25, k26, k27, k28 = (kern[c, 2, 0, 0], kern[c, 2, 1, 0], kern[c, 2, 2, 0], kern[c, 2, 3, 0], kern[c, 2, 4, 0], kern[c, 2, 5, 0], kern[c, 2, 6, 0], kern[c, 2, 7, 0], kern[c, 2, 8, 0])
        k30, k31, k32, k33, k34, k35, k36, k37, k38 = (kern[c, 3, 0, 0], kern[c, 3, 1, 0], kern[c, 3, 2, 0], kern[c, 3, 3, 0], kern[c, 3, 4, 0], kern[c, 3, 5, 0], kern[c, 3, 6, 0], kern[c, 3, 7, 0], kern[c, 3, 8, 0])
        k40, k41, k42, k43, k44, k45, k46, k47, k48 = (kern[c, 4, 0, 0], kern[c, 4, 1, 0], kern[c, 4, 2, 0], kern[c, 4, 3, 0], kern[c, 4, 4, 0], kern[c, 4, 5, 0], kern[c, 4, 6, 0], kern[c, 4, 7, 0], kern[c, 4, 8, 0])
        for b in range(batch):
            x0, x1, x2, x3, x4, x5, x6, x7, x8 = (src[n0, b], src[n1, b], src[n2, b], src[n3, b], src[n4, b], src[n5, b],
                                                  src[n6, b], src[n7, b], src[n8, b])
            q_out[0, p, b] = reward[0, p, b] + k00 * x0 + k01 * x1 + k02 * x2 + k03 * x3 + k04 * x4 + k05 * x5 + k06 * x6 + k07 * x7 + k08 * x8
            q_out[1, p, b] = reward[1, p, b] + k10 * x0 + k11 * x1 + k12 * x2 + k13 * x3 + k14 * x4 + k15 * x5 + k16 * x6 + k17 * x7 + k18 * x8
            q_out[2, p, b] = reward[2, p, b] + k20 * x0 + k21 * x1 + k22 * x2 + k23 * x3 + k24 * x4 + k25 * x5 + k26 * x6 + k27 * x7 + k28 * x8
            q_out[3, p, b] = reward[3, p, b] + k30 * x0 + k31 * x1 + k32 * x2 + k33 * x3 + k34 * x4 + k35 * x5 + k36 * x6 + k37 * x7 + k38 * x8
            q_out[4, p, b] = reward[4, p, b] + k40 * x0 + k41 * x1 + k42 * x2 + k43 * x3 + k44 * x4 + k45 * x5 + k46 * x6 + k47 * x7 + k48 * x8


@kernel(contract=True)
def _vi5_lane_max(src, nbt, reward, kern, dst, arg):  # pragma: no cover - compiled
    """One iteration of ``_vi_forward5`` over all cells: V_it and its first maximal action, per-lane kernels
    (kern (P, B/8, A*9, 8), ``cell_kernels_blocked``).

    Lane-blocked and flat-indexed so that the 45 kernel loads of a vector are at constant offsets from one
    pointer: over (P, A, 9, B) rows, whose stride is known at run time only, LLVM walked a chain of 44 pointer
    additions per vector. ~15 % faster; the same sums in the same order."""
    cells, batch = reward.shape[1], reward.shape[2]
    blocks = batch // 8
    kf = kern.reshape(kern.size)  # flat: a lane block's 45 kernels at constant offsets from u
    for p in range(cells):
        n0, n1, n2, n3, n4, n5, n6, n7, n8 = (nbt[p, 0], nbt[p, 1], nbt[p, 2], nbt[p, 3], nbt[p, 4], nbt[p, 5],
                                              nbt[p, 6], nbt[p, 7], nbt[p, 8])
        for j in range(blocks):
            base = np.uint64((p * blocks + j) * 360)  # unsigned: no negative-index wraparound test per load
            for l in range(8):  # a literal trip count: one vector, no remainder
                b = 8 * j + l
                u = base + np.uint64(l)
                x0, x1, x2, x3, x4, x5, x6, x7, x8 = (src[n0, b], src[n1, b], src[n2, b], src[n3, b], src[n4, b],
                                                      src[n5, b], src[n6, b], src[n7, b], src[n8, b])
                q0 = reward[0, p, b] + kf[u + np.uint64(0)] * x0 + kf[u + np.uint64(8)] * x1 + kf[u + np.uint64(16)] * x2 + kf[u + np.uint64(24)] * x3 + kf[u + np.uint64(32)] * x4 + kf[u + np.uint64(40)] * x5 + kf[u + np.uint64(48)] * x6 + kf[u + np.uint64(56)] * x7 + kf[u + np.uint64(64)] * x8
                q1 = reward[1, p, b] + kf[u + np.uint64(72)] * x0 + kf[u + np.uint64(80)] * x1 + kf[u + np.uint64(88)] * x2 + kf[u + np.uint64(96)] * x3 + kf[u + np.uint64(104)] * x4 + kf[u + np.uint64(112)] * x5 + kf[u + np.uint64(120)] * x6 + kf[u + np.uint64(128)] * x7 + kf[u + np.uint64(136)] * x8
                q2 = reward[2, p, b] + kf[u + np.uint64(144)] * x0 + kf[u + np.uint64(152)] * x1 + kf[u + np.uint64(160)] * x2 + kf[u + np.uint64(168)] * x3 + kf[u + np.uint64(176)] * x4 + kf[u + np.uint64(184)] * x5 + kf[u + np.uint64(192)] * x6 + kf[u + np.uint64(200)] * x7 + kf[u + np.uint64(208)] * x8
                q3 = reward[3, p, b] + kf[u + np.uint64(216)] * x0 + kf[u + np.uint64(224)] * x1 + kf[u + np.uint64(232)] * x2 + kf[u + np.uint64(240)] * x3 + kf[u + np.uint64(248)] * x4 + kf[u + np.uint64(256)] * x5 + kf[u + np.uint64(264)] * x6 + kf[u + np.uint64(272)] * x7 + kf[u + np.uint64(280)] * x8
                q4 = reward[4, p, b] + kf[u + np.uint64(288)] * x0 + kf[u + np.uint64(296)] * x1 + kf[u + np.uint64(304)] * x2 + kf[u + np.uint64(312)] * x3 + kf[u + np.uint64(320)] * x4 + kf[u + np.uint64(328)] * x5 + kf[u + np.uint64(336)] * x6 + kf[u + np.uint64(344)] * x7 + kf[u + np.uint64(352)] * x8
                m, i = _first_max5(q0, q1, q2, q3, q4)
                dst[p, b] = m
                arg[p, b] = i


@kernel(contract=True)
def _vi5_lane_q(src, nbt, reward, kern, q_out):  # pragma: no cover - compiled
    """One iteration of ``_vi_forward5`` over all cells: Q_K, per-lane kernels (kern (P, B/8, A*9, 8))."""
    cells, batch = reward.shape[1], reward.shape[2]
    blocks = batch // 8
    kf = kern.reshape(kern.size)  # flat: a lane block's 45 kernels at constant offsets from u
    for p in range(cells):
        n0, n1, n2, n3, n4, n5, n6, n7, n8 = (nbt[p, 0], nbt[p, 1], nbt[p, 2], nbt[p, 3], nbt[p, 4], nbt[p, 5],
                                              nbt[p, 6], nbt[p, 7], nbt[p, 8])
        for j in range(blocks):
            base = np.uint64((p * blocks + j) * 360)  # unsigned: no negative-index wraparound test per load
            for l in range(8):  # a literal trip count: one vector, no remainder
                b = 8 * j + l
                u = base + np.uint64(l)
                x0, x1, x2, x3, x4, x5, x6, x7, x8 = (src[n0, b], src[n1, b], src[n2, b], src[n3, b], src[n4, b],
                                                      src[n5, b], src[n6, b], src[n7, b], src[n8, b])
                q_out[0, p, b] = reward[0, p, b] + kf[u + np.uint64(0)] * x0 + kf[u + np.uint64(8)] * x1 + kf[u + np.uint64(16)] * x2 + kf[u + np.uint64(24)] * x3 + kf[u + np.uint64(32)] * x4 + kf[u + np.uint64(40)] * x5 + kf[u + np.uint64(48)] * x6 + kf[u + np.uint64(56)] * x7 + kf[u + np.uint64(64)] * x8
                q_out[1, p, b] = reward[1, p, b] + kf[u + np.uint64(72)] * x0 + kf[u + np.uint64(80)] * x1 + kf[u + np.uint64(88)] * x2 + kf[u + np.uint64(96)] * x3 + kf[u + np.uint64(104)] * x4 + kf[u + np.uint64(112)] * x5 + kf[u + np.uint64(120)] * x6 + kf[u + np.uint64(128)] * x7 + kf[u + np.uint64(136)] * x8
                q_out[2, p, b] = reward[2, p, b] + kf[u + np.uint64(144)] * x0 + kf[u + np.uint64(152)] * x1 + kf[u + np.uint64(160)] * x2 + kf[u + np.uint64(168)] * x3 + kf[u + np.uint64(176)] * x4 + kf[u + np.uint64(184)] * x5 + kf[u + np.uint64(192)] * x6 + kf[u + np.uint64(200)] * x7 + kf[u + np.uint64(208)] * x8
                q_out[3, p, b] = reward[3, p, b] + kf[u + np.uint64(216)] * x0 + kf[u + np.uint64(224)] * x1 + kf[u + np.uint64(232)] * x2 + kf[u + np.uint64(240)] * x3 + kf[u + np.uint64(248)] * x4 + kf[u + np.uint64(256)] * x5 + kf[u + np.uint64(264)] * x6 + kf[u + np.uint64(272)] * x7 + kf[u + np.uint64(280)] * x8
                q_out[4, p, b] = reward[4, p, b] + kf[u + np.uint64(288)] * x0 + kf[u + np.uint64(296)] * x1 + kf[u + np.uint64(304)] * x2 + kf[u + np.uint64(312)] * x3 + kf[u + np.uint64(320)] * x4 + kf[u + np.uint64(328)] * x5 + kf[u + np.uint64(336)] * x6 + kf[u + np.uint64(344)] * x7 + kf[u + np.uint64(352)] * x8


@kernel
def vi_forward(reward, kern, nb, k, values, best, q_out):  # pragma: no cover - compiled
    """Q_K into ``q_out`` (A, P, B), and V_it into values[it % len(values)] for it = 1..K-1 (pass K rows to
    keep them all, 2 to ping-pong), the first maximal action into best[(it - 1) % len(best)] (pass K-1 rows to
    keep them all, one scratch row otherwise). ``kern``: per cell and lane, lane-blocked (P, B/8, A*9, 8) from
    ``cell_kernels_blocked`` (B a multiple of 8), or shared by the lanes (P or 1, A, 9, 1), broadcast where the
    first dimension is 1 (QMDP-Net: (1, A, 9, 1); TransNet on one map for the whole batch: (P, A, 9, 1), which
    needs no per-lane loads). Its last dimension tells the two apart.
    """
    if reward.shape[0] == 5:  # both networks: the fused pass
        _vi_forward5(reward, kern, nb, k, values, best, q_out)
    else:
        _vi_forward_any(reward, kern, nb, k, values, best, q_out)


@kernel
def _vi_forward_any(reward, kern, nb, k, values, best, q_out):  # pragma: no cover - compiled
    """``vi_forward`` for any number of actions: per cell and action one pass over the lanes, then the max."""
    num_actions, cells, batch = reward.shape
    nbest = best.shape[0]
    per_lane, per_cell = kern.shape[3] > 1, kern.shape[0] > 1
    nvals = values.shape[0]
    qa = np.empty(batch, reward.dtype)  # Q_it(a, p, .) of the action in hand
    vm = np.empty(batch, reward.dtype)  # running max over the actions so far
    am = np.empty(batch, np.int8)  # and its first argmax
    for it in range(1, k + 1):
        src = values[(it - 1) % nvals]
        last = it == k
        for p in range(cells):
            r0, r1, r2, r3, r4, r5, r6, r7, r8 = (nb[0, p], nb[1, p], nb[2, p], nb[3, p], nb[4, p], nb[5, p],
                                                  nb[6, p], nb[7, p], nb[8, p])
            s0, s1, s2, s3, s4, s5, s6, s7, s8 = (src[r0], src[r1], src[r2], src[r3], src[r4], src[r5], src[r6],
                                                  src[r7], src[r8])
            for a in range(num_actions):
                rew = reward[a, p]
                if it == 1:  # V_0 = 0: Q_1 = R
                    for b in range(batch):
                        qa[b] = rew[b]
                elif per_lane:  # kern (P, B/8, A*9, 8), lane-blocked
                    t = a * 9
                    for j in range(batch // 8):
                        kb = kern[p, j]
                        for l in range(8):
                            b = 8 * j + l
                            qa[b] = (rew[b] + kb[t, l] * s0[b] + kb[t + 1, l] * s1[b] + kb[t + 2, l] * s2[b]
                                     + kb[t + 3, l] * s3[b] + kb[t + 4, l] * s4[b] + kb[t + 5, l] * s5[b]
                                     + kb[t + 6, l] * s6[b] + kb[t + 7, l] * s7[b] + kb[t + 8, l] * s8[b])
                else:
                    ka = kern[p if per_cell else 0, a]
                    k0, k1, k2, k3, k4, k5, k6, k7, k8 = (ka[0, 0], ka[1, 0], ka[2, 0], ka[3, 0], ka[4, 0], ka[5, 0],
                                                          ka[6, 0], ka[7, 0], ka[8, 0])
                    for b in range(batch):
                        qa[b] = (rew[b] + k0 * s0[b] + k1 * s1[b] + k2 * s2[b] + k3 * s3[b] + k4 * s4[b]
                                 + k5 * s5[b] + k6 * s6[b] + k7 * s7[b] + k8 * s8[b])
                if last:
                    out = q_out[a, p]
                    for b in range(batch):
                        out[b] = qa[b]
                elif a == 0:
                    for b in range(batch):
                        vm[b] = qa[b]
                        am[b] = 0
                else:
                    for b in range(batch):
                        x = qa[b]
                        m = vm[b]
                        take = (x > m) | (x != x)  # strictly greater keeps the first maximum; NaN wins
                        vm[b] = x if take else m
                        am[b] = a if take else am[b]
            if not last:
                dst = values[it % nvals, p]
                for b in range(batch):
                    dst[b] = vm[b]
                if nbest > 0:
                    arg = best[(it - 1) % nbest, p]
                    for b in range(batch):
                        arg[b] = am[b]


@kernel
def _vi_backward_iteration(it, k, dv, prev, nbt, best, classes, table, acc_r, acc_t, kbest, dv_prev, grad_reward,
                           grad_table):  # pragma: no cover - compiled
    """Iteration ``it`` (K-1 .. 1) of ``vi_backward``, cell by cell: the events of the cell (runs of one action
    that end here are filed under it, best_{it+1}), acc_r += dV_it, then for it > 1 the taps: acc_t += V_{it-1}(nb)
    dV_it and dV_{it-1} = fold(kbest dV_it) into dv_prev (written). acc_t and kbest are (P, 9, B), so a cell's
    taps are one block, which its events and its tap loop touch one after the other.

    One call per iteration with every array an argument: as local arrays of ``vi_backward`` they were not
    ``noalias`` (LLVM tested the rows of each lane loop against each other at run time), and filing all events
    of an iteration before its tap loop fetched each event's 9 accumulators and kernels a second time (about
    half of the backward went to events). The same operations in the same order per entry: the same bits."""
    cells, batch = acc_r.shape
    taps = it > 1
    if taps:
        for r in range(dv_prev.shape[0]):
            for b in range(batch):
                dv_prev[r, b] = 0
    now, before = it - 1, it  # best[now] = best_it, best[before] = best_{it+1}
    for p in range(cells):
        if it < k - 1:
            differ = 0
            for b in range(batch):  # branch-free (vectorised) test first: most cells have no event
                differ |= best[now, p, b] ^ best[before, p, b]
            if differ != 0:
                for b in range(batch):
                    if best[now, p, b] != best[before, p, b]:
                        c, old, new = classes[p, b], best[before, p, b], best[now, p, b]
                        grad_reward[old, p, b] += acc_r[p, b]
                        acc_r[p, b] = 0
                        for n in range(9):
                            grad_table[c, old, n] += acc_t[p, n, b]
                            acc_t[p, n, b] = 0
                            kbest[p, n, b] = table[c, new, n]
        for b in range(batch):
            acc_r[p, b] += dv[p, b]
        if taps:
            for n in range(9):
                r = nbt[p, n]
                for b in range(batch):
                    g = dv[p, b]
                    acc_t[p, n, b] += prev[r, b] * g
                    dv_prev[r, b] += kbest[p, n, b] * g


@kernel
def _vi5_step_taps(grad_q, kern, taps):  # pragma: no cover - compiled
    """Step K of ``vi_backward`` with per-lane kernels and A = 5: taps[p, n] = sum_a K_p[a, n] dQ_K(a, p), per lane.
    kern (P, B/8, 45, 8) and taps (P+1, B/8, 9, 8) lane-blocked and flat (taps: cell P untouched), so every load and
    store of a vector of 8 lanes is at a constant offset from one pointer (as ``_vi5_lane_*``)."""
    cells, batch = grad_q.shape[1], grad_q.shape[2]
    blocks = batch // 8
    kf = kern.reshape(kern.size)
    for p in range(cells):
        for j in range(blocks):
            base = np.uint64((p * blocks + j) * 360)
            out = np.uint64((p * blocks + j) * 72)
            for l in range(8):
                b = 8 * j + l
                u, w = base + np.uint64(l), out + np.uint64(l)
                g0, g1, g2, g3, g4 = grad_q[0, p, b], grad_q[1, p, b], grad_q[2, p, b], grad_q[3, p, b], grad_q[4, p, b]
                for n in range(9):
                    o = np.uint64(8 * n)
                    taps[w + o] = (kf[u + o] * g0 + kf[u + o + np.uint64(72)] * g1 + kf[u + o + np.uint64(144)] * g2
                                   + kf[u + o + np.uint64(216)] * g3 + kf[u + o + np.uint64(288)] * g4)


@kernel
def _fold_taps(taps, nbm, dv):  # pragma: no cover - compiled
    """dv[q] = sum_n taps[nbm[n, q], n]: each cell's tap n added to the cell it reaches, gathered at the target (one
    store per entry instead of nine read-modify-writes). taps (P+1, B/8, 9, 8) with cell P zero, nbm (9, P) the
    mirrored neighbour index (``transition.neighbour_index(mirrored=True)``: the cell whose tap n reaches q, P if
    outside the grid), dv (P+1, B) rows 0..P-1 written."""
    cells, batch = nbm.shape[1], dv.shape[1]
    for q in range(cells):
        m0, m1, m2, m3, m4, m5, m6, m7, m8 = (nbm[0, q], nbm[1, q], nbm[2, q], nbm[3, q], nbm[4, q], nbm[5, q],
                                              nbm[6, q], nbm[7, q], nbm[8, q])
        for j in range(batch // 8):
            for l in range(8):
                dv[q, 8 * j + l] = (taps[m0, j, 0, l] + taps[m1, j, 1, l] + taps[m2, j, 2, l] + taps[m3, j, 3, l]
                                    + taps[m4, j, 4, l] + taps[m5, j, 5, l] + taps[m6, j, 6, l] + taps[m7, j, 7, l]
                                    + taps[m8, j, 8, l])


@kernel(slp=True)
def _lane_table_gradient(grad_q, last_v, nbt, classes, grad_table):  # pragma: no cover - compiled
    """Step K of ``vi_backward`` with per-lane classes: grad_table[c(p, b), a, n] += V_{K-1}(nb(n, p), b) dQ_K(a, p, b),
    cells, lanes, actions and taps in turn (the same adds in the same order as before: the same bits), the cell's
    neighbour rows and the lane's class hoisted as unsigned indices. Bound by its 45 read-modify-writes per (cell,
    lane), which LLVM's SLP vectoriser (``kernel(slp=True)``) packs nine at a time: 0.19-0.20 -> 0.12 ms at B = 104,
    10x10, 16 classes (Zen 4; 0.22-0.27 -> 0.13 ms on Zen 1), the same bits."""
    num_actions, cells, batch = grad_q.shape
    for p in range(cells):
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = (np.uint64(nbt[p, 0]), np.uint64(nbt[p, 1]), np.uint64(nbt[p, 2]),
                                              np.uint64(nbt[p, 3]), np.uint64(nbt[p, 4]), np.uint64(nbt[p, 5]),
                                              np.uint64(nbt[p, 6]), np.uint64(nbt[p, 7]), np.uint64(nbt[p, 8]))
        for b in range(batch):
            c = np.uint64(classes[p, b])
            x0, x1, x2, x3, x4 = last_v[r0, b], last_v[r1, b], last_v[r2, b], last_v[r3, b], last_v[r4, b]
            x5, x6, x7, x8 = last_v[r5, b], last_v[r6, b], last_v[r7, b], last_v[r8, b]
            for a in range(num_actions):
                g = grad_q[a, p, b]
                grad_table[c, a, 0] += x0 * g
                grad_table[c, a, 1] += x1 * g
                grad_table[c, a, 2] += x2 * g
                grad_table[c, a, 3] += x3 * g
                grad_table[c, a, 4] += x4 * g
                grad_table[c, a, 5] += x5 * g
                grad_table[c, a, 6] += x6 * g
                grad_table[c, a, 7] += x7 * g
                grad_table[c, a, 8] += x8 * g


@kernel
def vi_backward(grad_q, table, kern, classes, nb, nbm, values, best, grad_reward, grad_table,
                step_taps):  # pragma: no cover - compiled
    """grad_q (A, P, B) = dL/dQ_K -> grad_reward (A, P, B) (written) and grad_table (C, A, 9) (added to,
    pass zeros). ``nb`` and ``nbm`` (9, P): ``transition.neighbour_index``, plain and mirrored. ``values`` (K, P+1, B) and ``best`` (K-1, P, B) as ``vi_forward`` wrote them (all rows
    kept); ``kern`` and ``classes`` as given to it (classes all 0 for QMDP-Net). ``step_taps``: step K's taps
    (below) when the caller computed them (``cpu_permute.step_taps_perm``, which then passes a (1, 1, 45, 8)
    placeholder for ``kern``), else an empty array.

    For k < K, dQ_k = onehot(best_k) dV_k, so dV_{k-1} = fold(K_{best_k} dV_k) and a lane's R and table
    gradients are filed under the action it used at k. That action rarely changes from one iteration to
    the next, so each lane sums them (acc_r, acc_t) while it stays the same, and files the sums when it
    changes (an "event") and once at the end. ``kbest`` holds each lane's kernel for its current action
    and is rewritten at events only.

    Step K with per-lane kernels and A = 5 (TransNet): each cell's nine taps are summed over the actions first
    (``_vi5_step_taps``) and gathered at the cells they reach (``_fold_taps``), instead of 45 read-modify-write
    passes per cell with a row view per (action, tap, lane block): 0.49-0.60 ms -> 0.09 ms at B = 104, 10x10
    (other last bits: the actions are summed before the taps are added).
    """
    num_actions, cells, batch = grad_q.shape
    k = values.shape[0]
    per_lane, per_cell = kern.shape[3] > 1, kern.shape[0] > 1
    for a in range(num_actions):
        for p in range(cells):
            for b in range(batch):
                grad_reward[a, p, b] = grad_q[a, p, b]
    if k == 1:  # Q_1 = R: no kernel involved
        return
    dtype = grad_q.dtype
    dv = np.zeros((cells + 1, batch), dtype)  # dL/dV_it; row P collects the out-of-grid taps (ignored)
    dv_prev = np.zeros((cells + 1, batch), dtype)
    acc_r = np.zeros((cells, batch), dtype)
    acc_t = np.zeros((cells, 9, batch), dtype)
    kbest = np.empty((cells, 9, batch), dtype)
    nbt = np.ascontiguousarray(nb.T)  # (P, 9)

    # step K: the incoming gradient is dense over the actions
    shared = table.shape[0] == 1  # QMDP-Net
    lane = np.zeros((num_actions if shared else 0, 9, batch), dtype)
    last_v = values[k - 1]
    taps_first = per_lane and num_actions == 5
    if taps_first:  # per-lane kernels: each cell's 9 taps summed over the actions, then gathered into dV
        blocks = batch // 8
        if step_taps.size > 0:
            taps = step_taps
        else:
            taps = np.zeros((cells + 1) * blocks * 72, dtype)  # (P+1, B/8, 9, 8) lane-blocked; cell P: zero
            _vi5_step_taps(grad_q, kern, taps)
        _fold_taps(taps.reshape(cells + 1, blocks, 9, 8), nbm, dv)
    for p in range(cells):
        for a in range(0 if taps_first else num_actions):  # else: each (action, tap) added into the reached row
            g_row = grad_q[a, p]
            for n in range(9):
                d_row = dv[nb[n, p]]
                if per_lane:  # kern (P, B/8, A*9, 8), lane-blocked
                    t = a * 9 + n
                    for j in range(batch // 8):
                        kb = kern[p, j]
                        for l in range(8):
                            d_row[8 * j + l] += kb[t, l] * g_row[8 * j + l]
                else:
                    kn = kern[p if per_cell else 0, a, n, 0]
                    for b in range(batch):
                        d_row[b] += kn * g_row[b]
        if shared:  # one kernel per action: the table gradient is summed in lane vectors, filed below
            for a in range(num_actions):
                g_row = grad_q[a, p]
                for n in range(9):
                    v_row, l_row = last_v[nb[n, p]], lane[a, n]
                    for b in range(batch):
                        l_row[b] += v_row[b] * g_row[b]
    if shared:
        for a in range(num_actions):
            for n in range(9):
                total = 0.0
                for b in range(batch):
                    total += lane[a, n, b]
                grad_table[0, a, n] += total
    else:  # per-lane classes: each lane adds to 45 different entries in turn, so the adds pipeline
        _lane_table_gradient(grad_q, last_v, nbt, classes, grad_table)

    for p in range(cells):
        for b in range(batch):
            c, a = np.uint64(classes[p, b]), np.uint64(best[k - 2, p, b])  # unsigned: no wraparound code per load
            for n in range(9):
                kbest[p, n, b] = table[c, a, n]
    for it in range(k - 1, 0, -1):  # V_0 = 0: at it = 1 no kernel gradient and nothing further back
        _vi_backward_iteration(it, k, dv, values[it - 1], nbt, best, classes, table, acc_r, acc_t, kbest, dv_prev,
                               grad_reward, grad_table)
        dv, dv_prev = dv_prev, dv

    for p in range(cells):  # the runs still open used best_1 (acc_t: best_2, which an event at 1 filed)
        for b in range(batch):
            c, a = np.uint64(classes[p, b]), np.uint64(best[0, p, b])
            grad_reward[a, p, b] += acc_r[p, b]
            for n in range(9):
                grad_table[c, a, n] += acc_t[p, n, b]


# -- belief filter ---------------------------------------------------------------------------------


@kernel
def _columns(classes, act, num_actions, out):  # pragma: no cover - compiled
    """out (P+1, B) uint32 = classes * A + act: each lane's column of the flat (9, C*A) kernel table. Unsigned, so
    that the lookups it indexes carry no negative-index wraparound code (~4 instructions per lookup: the filter's
    gathers are a handful of instructions each)."""
    rows, batch = classes.shape
    for p in range(rows):
        cls, o = classes[p], out[p]
        for b in range(batch):
            o[b] = cls[b] * num_actions + act[b]


@kernel
def _normalise_step(cur, cells, total, sums_t):  # pragma: no cover - compiled
    """b_t = w / (sum(w) + 1e-8) in place on rows 0..P-1 of cur; sums_t (B,) gets the denominators."""
    for b in range(total.shape[0]):
        sums_t[b] = total[b] + 1e-8
    for p in range(cells):
        w_row = cur[p]
        for b in range(total.shape[0]):
            w_row[b] = w_row[b] / sums_t[b]


@kernel
def _normalise_step_backward(grad_t, carried, cur, pred_t, z_t, sums_t, g, dot, grad_z_t, du):  # pragma: no cover
    """Backward of a filter step's weighting (w = pred * Z) and ``_normalise_step`` for one step: G = dL/db_t (grad_t + carried from step
    t+1) -> dL/dw = (G - <G, b_t>) / s, grad_z_t = dL/dw * pred, du = dL/dw * Z (all written)."""
    cells, batch = g.shape
    dot[:] = 0
    for p in range(cells):
        for b in range(batch):
            g[p, b] = grad_t[p, b] + carried[p, b]
            dot[b] += g[p, b] * cur[p, b]
    for p in range(cells):
        for b in range(batch):
            dw = (g[p, b] - dot[b]) / sums_t[b]
            grad_z_t[p, b] = dw * pred_t[p, b]
            du[p, b] = dw * z_t[p, b]


@kernel
def _step_weights(flat, act, out):  # pragma: no cover - compiled
    """out (9, B) = flat[n, act[b]]: each lane's tap weights for its action when there is one class."""
    for n in range(9):
        tab, o = flat[n], out[n]
        for b in range(act.shape[0]):
            o[b] = tab[np.uint64(act[b])]  # unsigned: no negative-index wraparound code per lookup


@kernel
def _filter_forward_shared(flat, nb, actions, z_obs, beliefs, pred, sums):  # pragma: no cover - compiled
    """``filter_forward`` with one class: the lanes' weights are gathered once per step (``_step_weights``), so
    the tap loop is a plain vectorised multiply-add. Same sums in the same order: the same bits. (With one
    class the paper-literal and the exact filter are the same function.)"""
    steps = actions.shape[0]
    cells, batch = z_obs.shape[1], z_obs.shape[2]
    total = np.empty(batch, np.float64)
    wts = np.empty((9, batch), flat.dtype)
    nbt = np.ascontiguousarray(nb.T)  # (P, 9)
    for t in range(steps):
        _step_weights(flat, actions[t], wts)
        _filter_step_shared(wts, nbt, beliefs[t], z_obs[t], pred[t], beliefs[t + 1], total)
        _normalise_step(beliefs[t + 1], cells, total, sums[t])


@kernel
def _filter_step_shared(wts, nbt, prev, z_t, pred_t, cur, total):  # pragma: no cover - compiled
    """One step of ``_filter_forward_shared``: pred = sum_n wts[n] prev(nb(n, p)), w = pred * Z into ``cur``, and
    ``total`` (B,) = sum_p w. One kernel call per step, arrays indexed in full with each cell's rows hoisted: as
    ``noalias`` arguments of their own call, ``prev`` and ``cur`` (rows of one array) need no run-time overlap
    tests, and there is no row view per tap (see ``_vi_forward5``)."""
    cells, batch = z_t.shape
    zero = np.zeros(1, z_t.dtype)[0]  # the accumulator's type (float32 sums stay float32)
    for b in range(batch):
        total[b] = 0
    for p in range(cells):
        n0, n1, n2, n3, n4, n5, n6, n7, n8 = (nbt[p, 0], nbt[p, 1], nbt[p, 2], nbt[p, 3], nbt[p, 4], nbt[p, 5],
                                              nbt[p, 6], nbt[p, 7], nbt[p, 8])
        for b in range(batch):
            acc = zero
            acc += wts[0, b] * prev[n0, b]
            acc += wts[1, b] * prev[n1, b]
            acc += wts[2, b] * prev[n2, b]
            acc += wts[3, b] * prev[n3, b]
            acc += wts[4, b] * prev[n4, b]
            acc += wts[5, b] * prev[n5, b]
            acc += wts[6, b] * prev[n6, b]
            acc += wts[7, b] * prev[n7, b]
            acc += wts[8, b] * prev[n8, b]
            pred_t[p, b] = acc
            w = acc * z_t[p, b]
            cur[p, b] = w
            total[b] += w


@kernel
def _filter_taps_shared_backward(du, wts, prev, nbt, carried, lane):  # pragma: no cover - compiled
    """The tap loop of one step of ``_filter_backward_shared``: carried (P+1, B) = dL/db_{t-1} and lane (9, B) =
    sum_p b_{t-1}(nb(n, p)) du(p), both written. Its own kernel so that the arrays are ``noalias`` arguments."""
    cells, batch = du.shape
    for r in range(carried.shape[0]):
        for b in range(batch):
            carried[r, b] = 0
    for n in range(9):
        for b in range(batch):
            lane[n, b] = 0
    for p in range(cells):
        for n in range(9):
            r = nbt[p, n]
            for b in range(batch):
                carried[r, b] += wts[n, b] * du[p, b]
                lane[n, b] += prev[r, b] * du[p, b]


@kernel
def _filter_backward_shared(grad_beliefs, flat, nb, actions, z_obs, beliefs, pred, sums, grad_flat, grad_z,
                            grad_b0):  # pragma: no cover - compiled
    """``filter_backward`` with one class. A lane's table column is its action at every cell, so its table gradient
    is summed over the cells in a lane vector first (vectorised) and filed once per step and lane, instead of one
    scalar add per (cell, lane, tap) into a handful of entries (a chain of dependent memory adds)."""
    steps = actions.shape[0]
    cells, batch = z_obs.shape[1], z_obs.shape[2]
    dtype = z_obs.dtype
    carried = np.zeros((cells + 1, batch), dtype)
    g = np.empty((cells, batch), dtype)
    du = np.empty((cells, batch), dtype)
    dot = np.empty(batch, np.float64)
    wts = np.empty((9, batch), flat.dtype)
    lane = np.empty((9, batch), dtype)  # per lane and tap: sum over the cells of b_{t-1}(nb(n, p)) dL/du(p)
    nbt = np.ascontiguousarray(nb.T)  # (P, 9)
    for t in range(steps - 1, -1, -1):
        cur, prev, act = beliefs[t + 1], beliefs[t], actions[t]
        _step_weights(flat, act, wts)
        _normalise_step_backward(grad_beliefs[t], carried, cur, pred[t], z_obs[t], sums[t], g, dot, grad_z[t], du)
        _filter_taps_shared_backward(du, wts, prev, nbt, carried, lane)
        for b in range(batch):
            a = np.uint64(act[b])
            for n in range(9):
                grad_flat[n, a] += lane[n, b]
    for p in range(cells + 1):
        for b in range(batch):
            grad_b0[p, b] = carried[p, b]


@kernel
def filter_forward(flat, num_actions, classes, nb, actions, z_obs, beliefs, exact, pred, sums, wts):  # pragma: no cover
    """T belief updates: b_t = normalise(f_T^F(b_{t-1})[a_t] * Z_t) with normalise(w) = w / (sum(w) + 1e-8).

    flat (9, C*A): the kernel table, tap first, column c*A + a; classes (P+1, B) int64 (row P: 0); actions
    (T, B) int64; z_obs (T, P, B) = Z_t; beliefs (T+1, P+1, B) with b_0 in row 0 and row P zero -> b_1..b_T
    written into rows 1..T. Also written, for the backward: pred (T, P, B) = f_T^F(b_{t-1})[a_t], sums (T, B), and
    with several classes, when wts is (T, P, 9, B), every weight the steps used (pass a (0, 0, 9, 0) array when no
    backward follows; unused with one class).

    A cell's tap-n weight is table[c, a_t, n] with c the class of the cell itself (paper-literal) or, with
    ``exact``, of the source cell nb(n, p). Each lane looks it up in the small table (a gather by column), and the
    forward keeps what it gathered (1.4 MB at B = 100, 10x10, T = 4): the backward's tap loop then reads it as lane
    vectors instead of gathering the same 9 weights per (step, cell, lane) again (~0.4 ms a training step). Not
    materialised for the forward itself: each weight is used once there, so a separate pass would only add memory
    traffic, which dominates on large maps (the evaluation's filter, T = 1, keeps nothing).
    """
    if flat.shape[1] == num_actions:  # one class (QMDP-Net): a lane's tap weights are the same at every cell
        _filter_forward_shared(flat, nb, actions, z_obs, beliefs, pred, sums)
        return
    steps = actions.shape[0]
    cells, batch = z_obs.shape[1], z_obs.shape[2]
    keep = wts.shape[0] == steps
    total = np.empty(batch, np.float64)
    col = np.empty((cells + 1, batch), np.uint32)
    for t in range(steps):
        _columns(classes, actions[t], num_actions, col)
        if keep:
            _filter_step_keep(flat, col, nb, exact, beliefs[t], z_obs[t], pred[t], beliefs[t + 1], total, wts[t])
        else:
            _filter_step(flat, col, nb, exact, beliefs[t], z_obs[t], pred[t], beliefs[t + 1], total)
        _normalise_step(beliefs[t + 1], cells, total, sums[t])


@kernel
def _filter_step(flat, col, nb, exact, prev, z_t, pred_t, cur, total):  # pragma: no cover - compiled
    """One step of ``filter_forward`` (several classes), as ``_filter_step_shared`` with each lane's weight
    gathered from the table by its column ``col`` (of the source cell with ``exact``, else of the cell)."""
    cells, batch = z_t.shape
    zero = np.zeros(1, z_t.dtype)[0]
    for b in range(batch):
        total[b] = 0
    for p in range(cells):
        n0, n1, n2, n3, n4, n5, n6, n7, n8 = (nb[0, p], nb[1, p], nb[2, p], nb[3, p], nb[4, p], nb[5, p],
                                              nb[6, p], nb[7, p], nb[8, p])
        if exact:  # the class of the source cell
            c0, c1, c2, c3, c4, c5, c6, c7, c8 = n0, n1, n2, n3, n4, n5, n6, n7, n8
        else:  # the class of the cell itself
            c0 = c1 = c2 = c3 = c4 = c5 = c6 = c7 = c8 = p
        for b in range(batch):
            acc = zero
            acc += flat[0, col[c0, b]] * prev[n0, b]
            acc += flat[1, col[c1, b]] * prev[n1, b]
            acc += flat[2, col[c2, b]] * prev[n2, b]
            acc += flat[3, col[c3, b]] * prev[n3, b]
            acc += flat[4, col[c4, b]] * prev[n4, b]
            acc += flat[5, col[c5, b]] * prev[n5, b]
            acc += flat[6, col[c6, b]] * prev[n6, b]
            acc += flat[7, col[c7, b]] * prev[n7, b]
            acc += flat[8, col[c8, b]] * prev[n8, b]
            pred_t[p, b] = acc
            w = acc * z_t[p, b]
            cur[p, b] = w
            total[b] += w


@kernel
def _filter_step_keep(flat, col, nb, exact, prev, z_t, pred_t, cur, total, w_t):  # pragma: no cover - compiled
    """``_filter_step``, and every gathered weight into w_t (P, 9, B) for the backward (the same sums: the same bits).

    The same loop as ``_filter_step`` but for those stores, kept apart so that evaluation (no backward, T = 1, large
    maps) does not pay them; a flag tested inside the vectorised lane loop instead was not measured."""
    cells, batch = z_t.shape
    zero = np.zeros(1, z_t.dtype)[0]
    for b in range(batch):
        total[b] = 0
    for p in range(cells):
        n0, n1, n2, n3, n4, n5, n6, n7, n8 = (nb[0, p], nb[1, p], nb[2, p], nb[3, p], nb[4, p], nb[5, p],
                                              nb[6, p], nb[7, p], nb[8, p])
        if exact:
            c0, c1, c2, c3, c4, c5, c6, c7, c8 = n0, n1, n2, n3, n4, n5, n6, n7, n8
        else:
            c0 = c1 = c2 = c3 = c4 = c5 = c6 = c7 = c8 = p
        for b in range(batch):
            k0, k1, k2 = flat[0, col[c0, b]], flat[1, col[c1, b]], flat[2, col[c2, b]]
            k3, k4, k5 = flat[3, col[c3, b]], flat[4, col[c4, b]], flat[5, col[c5, b]]
            k6, k7, k8 = flat[6, col[c6, b]], flat[7, col[c7, b]], flat[8, col[c8, b]]
            w_t[p, 0, b], w_t[p, 1, b], w_t[p, 2, b], w_t[p, 3, b], w_t[p, 4, b] = k0, k1, k2, k3, k4
            w_t[p, 5, b], w_t[p, 6, b], w_t[p, 7, b], w_t[p, 8, b] = k5, k6, k7, k8
            acc = zero
            acc += k0 * prev[n0, b]
            acc += k1 * prev[n1, b]
            acc += k2 * prev[n2, b]
            acc += k3 * prev[n3, b]
            acc += k4 * prev[n4, b]
            acc += k5 * prev[n5, b]
            acc += k6 * prev[n6, b]
            acc += k7 * prev[n7, b]
            acc += k8 * prev[n8, b]
            pred_t[p, b] = acc
            w = acc * z_t[p, b]
            cur[p, b] = w
            total[b] += w


@kernel
def _filter_taps_backward(du, w_t, nb, carried):  # pragma: no cover - compiled
    """carried (P+1, B) = dL/db_{t-1} of one step of ``filter_backward`` (written), from the weights the forward kept
    (w_t (P, 9, B)); its own kernel so that the arrays are ``noalias`` arguments (no run-time overlap tests per tap
    loop)."""
    cells, batch = du.shape
    for r in range(carried.shape[0]):
        for b in range(batch):
            carried[r, b] = 0
    for p in range(cells):
        for n in range(9):
            r = nb[n, p]
            for b in range(batch):
                carried[r, b] += w_t[p, n, b] * du[p, b]


@kernel
def _filter_table_gradient(du, prev, col, nb, exact, grad_flat, grad_t):  # pragma: no cover - compiled
    """The table gradient of one step of ``filter_backward``: 9 different entries per lane in turn, so the adds
    pipeline. Paper-literal, one column per lane, its 9 taps adjacent in the transposed buffer grad_t (C*A, 9) (~20 %
    faster than grad_flat's columns); with ``exact`` each tap's column is its source cell's, into grad_flat (9, C*A).
    Its own kernel with the cell's neighbour rows hoisted and the columns unsigned (as local arrays of
    ``filter_backward`` the buffers were not ``noalias``): the same adds in the same order, so the same bits; the
    filter's backward 0.90 -> 0.83 ms (median of 16 alternating rounds, within the noise of the minimum)."""
    cells, batch = du.shape
    for p in range(cells):
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = (np.uint64(nb[0, p]), np.uint64(nb[1, p]), np.uint64(nb[2, p]),
                                              np.uint64(nb[3, p]), np.uint64(nb[4, p]), np.uint64(nb[5, p]),
                                              np.uint64(nb[6, p]), np.uint64(nb[7, p]), np.uint64(nb[8, p]))
        if exact:
            for b in range(batch):
                d = du[p, b]
                grad_flat[0, np.uint64(col[r0, b])] += prev[r0, b] * d
                grad_flat[1, np.uint64(col[r1, b])] += prev[r1, b] * d
                grad_flat[2, np.uint64(col[r2, b])] += prev[r2, b] * d
                grad_flat[3, np.uint64(col[r3, b])] += prev[r3, b] * d
                grad_flat[4, np.uint64(col[r4, b])] += prev[r4, b] * d
                grad_flat[5, np.uint64(col[r5, b])] += prev[r5, b] * d
                grad_flat[6, np.uint64(col[r6, b])] += prev[r6, b] * d
                grad_flat[7, np.uint64(col[r7, b])] += prev[r7, b] * d
                grad_flat[8, np.uint64(col[r8, b])] += prev[r8, b] * d
        else:
            for b in range(batch):
                d = du[p, b]
                c = np.uint64(col[p, b])
                grad_t[c, 0] += prev[r0, b] * d
                grad_t[c, 1] += prev[r1, b] * d
                grad_t[c, 2] += prev[r2, b] * d
                grad_t[c, 3] += prev[r3, b] * d
                grad_t[c, 4] += prev[r4, b] * d
                grad_t[c, 5] += prev[r5, b] * d
                grad_t[c, 6] += prev[r6, b] * d
                grad_t[c, 7] += prev[r7, b] * d
                grad_t[c, 8] += prev[r8, b] * d


@kernel
def filter_backward(grad_beliefs, flat, num_actions, classes, nb, actions, z_obs, beliefs, exact, pred, sums, wts,
                    grad_flat, grad_z, grad_b0):  # pragma: no cover
    """Backward of ``filter_forward``: grad_beliefs (T, P, B) = dL/db_1..b_T -> grad_flat (9, C*A) (added to,
    pass zeros), grad_z (T, P, B) and grad_b0 (P+1, B) (written; row P is scratch). ``wts``: what the forward kept
    ((T, P, 9, B) with several classes; unused with one)."""
    if flat.shape[1] == num_actions:  # one class (QMDP-Net), see ``_filter_backward_shared``
        _filter_backward_shared(grad_beliefs, flat, nb, actions, z_obs, beliefs, pred, sums, grad_flat, grad_z, grad_b0)
        return
    steps = actions.shape[0]
    cells, batch = z_obs.shape[1], z_obs.shape[2]
    dtype = z_obs.dtype
    carried = np.zeros((cells + 1, batch), dtype)  # dL/db_t from step t+1 (row P: scratch)
    g = np.empty((cells, batch), dtype)
    du = np.empty((cells, batch), dtype)
    dot = np.empty(batch, np.float64)
    col = np.empty((cells + 1, batch), np.uint32)
    grad_t = np.zeros((0 if exact else grad_flat.shape[1], 9), grad_flat.dtype)  # paper-literal: (C*A, 9)
    for t in range(steps - 1, -1, -1):
        cur, prev = beliefs[t + 1], beliefs[t]
        _columns(classes, actions[t], num_actions, col)
        _normalise_step_backward(grad_beliefs[t], carried, cur, pred[t], z_obs[t], sums[t], g, dot, grad_z[t], du)
        # pred(p) = sum_n flat[n, col] * b_{t-1}(nb(n, p)), the weights as the forward gathered them
        _filter_taps_backward(du, wts[t], nb, carried)
        _filter_table_gradient(du, prev, col, nb, exact, grad_flat, grad_t)
    for j in range(grad_t.shape[0]):
        for n in range(9):
            grad_flat[n, j] += grad_t[j, n]
    for p in range(cells + 1):
        for b in range(batch):
            grad_b0[p, b] = carried[p, b]


# -- TransNet's state classes ---------------------------------------------------------------------------


@kernel
def class_map(image, max_feature):  # pragma: no cover - compiled
    """``transition.class_map`` in one pass: image (B, H, W) float -> (ok, classes (B, H, W) int64). ok is False
    when a value is not an integer in [0, max_feature] (the caller then raises with the tensor path's message)."""
    batch, height, width = image.shape
    out = np.empty((batch, height, width), np.int64)
    m1 = max_feature + 1
    for v in image.ravel():
        if not (v >= 0 and v <= max_feature and v == np.floor(v)):  # also catches NaN
            return False, out
    for bi in range(batch):
        img = image[bi]
        for i in range(height):
            for j in range(width):
                north = np.int64(img[i - 1, j]) if i > 0 else 1  # outside the grid counts as an obstacle
                south = np.int64(img[i + 1, j]) if i + 1 < height else 1
                east = np.int64(img[i, j + 1]) if j + 1 < width else 1
                west = np.int64(img[i, j - 1]) if j > 0 else 1
                out[bi, i, j] = north + m1 * (south + m1 * (east + m1 * west))
    return True, out


# -- distinct input patches ------------------------------------------------------------------------


@kernel
def _patch_keys(x, weights, keys):  # pragma: no cover - compiled
    """keys (B*H*W,) = each cell's patch key sum_{c, n} x[c, cell + offset_n] * weights[c*9 + n] (zero padding),
    from a zero-padded integer copy of each image, indexed in full: a row view per (image row, channel, tap),
    as before, cost more than the arithmetic (0.82 -> 0.58 ms for the whole search at 100 x 2 x 10 x 10)."""
    batch, channels, height, width = x.shape
    cells = height * width
    padded = np.zeros((channels, height + 2, width + 2), np.int64)
    for bi in range(batch):
        for c in range(channels):
            for i in range(height):
                for j in range(width):
                    padded[c, i + 1, j + 1] = np.int64(x[bi, c, i, j])
        for i in range(height):
            for j in range(width):
                key = np.int64(0)
                for c in range(channels):
                    for n in range(9):
                        key += padded[c, i + n // 3, j + n % 3] * weights[c * 9 + n]
                keys[bi * cells + i * width + j] = key


@kernel
def distinct_patch_rows(x):  # pragma: no cover - compiled
    """x (B, C, H, W) -> (ok, patches (U, C*9), inverse (B, H*W)) as ``patches.distinct_patches``: the
    distinct zero-padded 3x3 patches, sorted by their key (digits in base max+1, column c*9 + n the
    (c*9 + n)-th digit), as ``torch.unique`` sorts them. ok is False (and the arrays empty) when x is not
    made of small non-negative integers; the caller then falls back to one row per cell."""
    batch, channels, height, width = x.shape
    cells, columns = height * width, channels * 9
    hi = 0.0
    for v in x.ravel():
        if not (v >= 0 and v == np.floor(v)):  # also catches NaN
            return False, np.empty((0, columns), x.dtype), np.empty((0, cells), np.int64)
        hi = max(hi, v)
    base = int(hi) + 1
    if columns * np.log2(base) >= 62:
        return False, np.empty((0, columns), x.dtype), np.empty((0, cells), np.int64)
    weights = np.empty(columns, np.int64)
    weights[0] = 1
    for j in range(1, columns):
        weights[j] = weights[j - 1] * base
    keys = np.empty(batch * cells, np.int64)
    _patch_keys(x, weights, keys)
    # distinct keys by open addressing (multiplicative hash), then sorted
    size = 2
    while size < 2 * keys.size:
        size *= 2
    slot_key = np.empty(size, np.int64)
    slot_id = np.full(size, -1, np.int64)
    seen = np.empty(keys.size, np.int64)  # distinct keys in order of first appearance
    first = np.empty(keys.size, np.int64)  # and the cell where each appears first
    ids = np.empty(keys.size, np.int64)
    count = 0
    for i in range(keys.size):
        key = keys[i]
        h = (key * np.int64(-7046029254386353131)) & (size - 1)
        while slot_id[h] >= 0 and slot_key[h] != key:
            h = (h + 1) & (size - 1)
        if slot_id[h] < 0:
            slot_id[h], slot_key[h], seen[count], first[count] = count, key, key, i
            count += 1
        ids[i] = slot_id[h]
    order = np.argsort(seen[:count])
    rank = np.empty(count, np.int64)
    for r in range(count):
        rank[order[r]] = r
    inverse = np.empty(keys.size, np.int64)
    for i in range(keys.size):
        inverse[i] = rank[ids[i]]
    patches = np.zeros((count, columns), x.dtype)  # copied from a cell that has the patch (no digit arithmetic)
    for r in range(count):
        cell = first[order[r]]
        bi, i, j = cell // cells, (cell % cells) // width, cell % width
        for c in range(channels):
            for n in range(9):
                ii, jj = i + n // 3 - 1, j + n % 3 - 1
                if 0 <= ii < height and 0 <= jj < width:
                    patches[r, c * 9 + n] = x[bi, c, ii, jj]
    return True, patches, inverse.reshape(batch, cells)


@kernel
def distinct_bit_rows(x):  # pragma: no cover - compiled
    """``patches.distinct_rows`` for rows of bits: x (N, F) float with F <= 16 -> (ok, rows (K, F) in x's dtype,
    inverse (N,) int64), the distinct rows in ascending order of their bits as an integer (column f = bit f). ok is
    False when an entry is neither 0 nor 1 (the caller then takes the general path)."""
    num, feats = x.shape
    keys = np.empty(num, np.int64)
    for i in range(num):
        key = 0
        for f in range(feats):
            v = x[i, f]
            if v == 1:
                key |= 1 << f
            elif v != 0:  # also NaN
                return False, np.empty((0, feats), x.dtype), keys
        keys[i] = key
    rank = np.full(1 << feats, -1, np.int64)
    for i in range(num):
        rank[keys[i]] = 0
    kinds = 0
    for key in range(1 << feats):  # ascending keys: the order of ``torch.unique``
        if rank[key] == 0:
            rank[key] = kinds
            kinds += 1
    rows = np.zeros((kinds, feats), x.dtype)
    for key in range(1 << feats):
        if rank[key] >= 0:
            for f in range(feats):
                rows[rank[key], f] = (key >> f) & 1
    for i in range(num):
        keys[i] = rank[keys[i]]
    return True, rows, keys


# -- gathering patch results back to the cells ----------------------------------------------------


@kernel
def gather_columns(src, index, out):  # pragma: no cover - compiled
    """out[r, x] = src[r, index[x]]: src (R, U), index (X,) int64 in [0, U), out (R, X)."""
    for r in range(src.shape[0]):
        s, o = src[r], out[r]
        for x in range(index.shape[0]):
            o[x] = s[index[x]]


@kernel
def scatter_add_columns(grad, index, out):  # pragma: no cover - compiled
    """out[r, index[x]] += grad[r, x], x ascending (the order of ``index_add_`` on one thread, so the same bits):
    grad (R, X), index (X,), out (R, U) (added to, pass zeros).

    Summed into a (U, R) buffer with the rows innermost: neighbouring cells often share a patch (the grid's
    border, open floor), and row by row each add then waited for the one before it into the same entry (a chain
    of store-to-load forwarding, ~10 cycles an add); the R rows of one cell are independent and overlap. The
    same adds in the same order per entry, so the same bits (out zero on entry, as every caller passes it); at
    training size (X = 10,000 cells, U = 1,064 patches) 675 -> 260 µs for R = 17, 112 -> 75 µs for R = 5."""
    rows, cols = grad.shape[0], out.shape[1]
    acc = _patch_sums(grad, index, cols)
    for r in range(rows):
        for u in range(cols):
            out[r, u] += acc[u, r]


@kernel
def _patch_sums(grad, index, units):  # pragma: no cover - compiled
    """acc (U, R) with acc[u, r] = sum of grad[r, x] over the cells x with index[x] = u, x ascending: the sums of
    ``scatter_add_columns`` (and the f_R/f_Z backward passes), with the rows innermost (see there)."""
    rows = grad.shape[0]
    acc = np.zeros((units, rows), grad.dtype)
    for x in range(index.shape[0]):
        u = np.uint64(index[x])  # unsigned: no negative-index wraparound code
        for r in range(rows):
            acc[u, r] += grad[r, x]
    return acc


# -- f_R's backward (``network._PatchModels``) ---------------------------------------------------------------------


@kernel
def reward_model_backward5(grad_reward, index, patches, w1, hidden, grad_w0t, grad_b0, grad_w1, grad_b1):  # pragma: no cover
    """Backward of f_R, r = W1 relu(W0 x + b0) + b1 on the distinct patches, and of its gather to the cells, for
    A = 5: grad_reward (5, X) (cell x reads patch index[x]), patches (U, F), w1 (5, H), hidden (U, H) = relu(W0 x +
    b0) -> grad_w0t (F, H) (W0's gradient transposed), grad_b0 (H,), grad_w1 (5, H), grad_b1 (5,) (all written).

    The cells' gradients are summed onto the patches as ``scatter_add_columns`` sums them (same adds, same order),
    then one pass over the patches builds each hidden row's gradient (W1^T g, masked by the ReLU) and files it into
    the three weight gradients while it is in L1: no (U, H) gradient is written (as tensor ops: four GEMMs, the
    ReLU's backward and two sums over (U, H) arrays larger than L2; ~0.7 -> 0.45 ms at U = 1,064 on AMD EPYC Zen 1).
    The first layer's gradient skips the patches' zero entries (exact). Arrays indexed in full, the patch's five
    output gradients hoisted: row views cost hundreds of cycles each in set-up and reference counting."""
    units, feats = patches.shape
    hid = hidden.shape[1]
    dtype = hidden.dtype
    g_r = _patch_sums(grad_reward, index, units)  # (U, 5)
    grad_w0t[:] = 0
    grad_b0[:] = 0
    grad_w1[:] = 0
    grad_b1[:] = 0
    gh = np.empty(hid, dtype)
    zero = np.zeros(1, dtype)[0]
    for u in range(units):
        g0, g1, g2, g3, g4 = g_r[u, 0], g_r[u, 1], g_r[u, 2], g_r[u, 3], g_r[u, 4]
        grad_b1[0] += g0
        grad_b1[1] += g1
        grad_b1[2] += g2
        grad_b1[3] += g3
        grad_b1[4] += g4
        for j in range(hid):
            h = hidden[u, j]
            v = g0 * w1[0, j] + g1 * w1[1, j] + g2 * w1[2, j] + g3 * w1[3, j] + g4 * w1[4, j]
            v = v if h > 0 else zero  # the ReLU's backward: the gradient where its output is positive
            gh[j] = v
            grad_b0[j] += v
            grad_w1[0, j] += g0 * h
            grad_w1[1, j] += g1 * h
            grad_w1[2, j] += g2 * h
            grad_w1[3, j] += g3 * h
            grad_w1[4, j] += g4 * h
        for f in range(feats):
            xv = patches[u, f]
            if xv != 0:
                for j in range(hid):
                    grad_w0t[f, j] += xv * gh[j]


@kernel
def observation_model_backward(g_z, patches, sig, z_t, total, grad_wz, grad_bz):  # pragma: no cover
    """Backward of f_Z, z = s / (sum_o s + 1e-8) with s = sigmoid(Wz x + bz) on the distinct patches: g_z (U, O) =
    dL/dz per patch, patches (U, F) (f_Z reads the first Fz columns), sig, z_t (O, U) and total (1, U) as the forward
    kept them -> grad_wz (O, Fz), grad_bz (O,) (written). Per patch, the tensor path's element-wise chain (dL/dz ->
    dL/ds -> dL/dpre) in its order, with the weight gradient skipping zero entries (exact): one pass instead of ~8
    tensor ops on (O, U) arrays."""
    num_obs, zfeats = grad_wz.shape
    units = patches.shape[0]
    dtype = sig.dtype
    grad_wz[:] = 0
    grad_bz[:] = 0
    zero = np.zeros(1, dtype)[0]
    for u in range(units):
        dot = zero
        for o in range(num_obs):
            dot += g_z[u, o] * z_t[o, u]
        tot = total[0, u]
        for o in range(num_obs):
            s = sig[o, u]
            gp = (g_z[u, o] - dot) / tot * s * (1 - s)
            grad_bz[o] += gp
            for f in range(zfeats):
                xv = patches[u, f]
                if xv != 0:
                    grad_wz[o, f] += gp * xv


# -- observation weighting and policy contraction (the rest of a training step's forward, cell-major) ------


@kernel
def gather_observations(table, obs_index, inverse, out):  # pragma: no cover - compiled
    """out (T, P, B) = table[obs_index[t, b], inverse[p, b]]: Z_t at every cell of every lane, read from the (K, U)
    table of sum_o f_O(o_k)_o f_Z(patch u)_o over the K distinct observations and U distinct patches of the block.
    obs_index (T, B) and inverse (P, B) int64."""
    steps, cells, batch = out.shape
    for t in range(steps):
        kind = obs_index[t]
        for p in range(cells):
            inv, dst = inverse[p], out[t, p]
            for b in range(batch):  # unsigned indices: no negative-index wraparound code per lookup
                dst[b] = table[np.uint64(kind[b]), np.uint64(inv[b])]


@kernel
def scatter_observations(grad, obs_index, inverse, out):  # pragma: no cover - compiled
    """The backward of ``gather_observations``: out (K, U) = the sum of grad (T, P, B) over the entries that read
    each table entry (written), summed t, p, b in turn."""
    for k in range(out.shape[0]):
        for u in range(out.shape[1]):
            out[k, u] = 0
    steps, cells, batch = grad.shape
    for t in range(steps):
        kind = obs_index[t]
        for p in range(cells):
            inv, g = inverse[p], grad[t, p]
            for b in range(batch):  # unsigned indices, as in ``gather_observations``
                out[np.uint64(kind[b]), np.uint64(inv[b])] += g[b]


@kernel
def policy_forward(q, beliefs, out):  # pragma: no cover - compiled
    """out (T, A, B) = sum_p Q_K(a, p) b_t(p): q (A, P, B), beliefs (T+1, P+1, B) as ``filter_forward`` wrote them
    (b_t in row t)."""
    num_actions, cells, batch = q.shape
    steps = out.shape[0]
    for t in range(steps):
        bel = beliefs[t + 1]
        for a in range(num_actions):
            o_row, q_row, b_row = out[t, a], q[a, 0], bel[0]
            for b in range(batch):
                o_row[b] = q_row[b] * b_row[b]
            for p in range(1, cells):
                q_row, b_row = q[a, p], bel[p]
                for b in range(batch):
                    o_row[b] += q_row[b] * b_row[b]


@kernel
def policy_backward(grad_out, q, beliefs, grad_beliefs, grad_q):  # pragma: no cover - compiled
    """Backward of ``policy_forward``: grad_out (T, A, B) -> grad_beliefs (T, P, B), grad_q (A, P, B) (written)."""
    num_actions, cells, batch = q.shape
    steps = grad_out.shape[0]
    for p in range(cells):
        for t in range(steps):
            gb_row, g_row, q_row = grad_beliefs[t, p], grad_out[t, 0], q[0, p]
            for b in range(batch):
                gb_row[b] = q_row[b] * g_row[b]
            for a in range(1, num_actions):
                g_row, q_row = grad_out[t, a], q[a, p]
                for b in range(batch):
                    gb_row[b] += q_row[b] * g_row[b]
        for a in range(num_actions):
            gq_row, g_row, b_row = grad_q[a, p], grad_out[0, a], beliefs[1, p]
            for b in range(batch):
                gq_row[b] = b_row[b] * g_row[b]
            for t in range(1, steps):
                g_row, b_row = grad_out[t, a], beliefs[t + 1, p]
                for b in range(batch):
                    gq_row[b] += b_row[b] * g_row[b]


# -- the policy head and the training loss (``network._PolicyLoss``) -----------------------------------------------


@kernel
def policy_loss_forward(q, weight, bias, labels, weights, probs):  # pragma: no cover - compiled
    """sum_i weights[i] * CE(f_pi(q_i), labels[i]) with f_pi(q) = weight q + bias: q (N, A), weight (A, A), bias
    (A,), labels (N,) int64 in [0, A), weights (N,) -> the sum (float64); probs (N, A) = softmax(f_pi(q)) written
    for the backward. CE as ``torch.nn.functional.cross_entropy``: max + log(sum exp(x - max)) - x[label]."""
    rows, num_actions = q.shape
    logits = np.empty(num_actions, np.float64)
    total = 0.0
    for i in range(rows):
        top = -np.inf
        for a in range(num_actions):
            s = bias[a]
            for k in range(num_actions):
                s += weight[a, k] * q[i, k]
            logits[a] = s
            if s > top or s != s:
                top = s
        se = 0.0
        for a in range(num_actions):
            se += np.exp(logits[a] - top)
        lse = top + np.log(se)
        for a in range(num_actions):
            probs[i, a] = np.exp(logits[a] - lse)
        total += weights[i] * (lse - logits[labels[i]])
    return total


@kernel
def policy_loss_backward(grad, q, weight, labels, weights, probs, grad_q, grad_weight, grad_bias):  # pragma: no cover
    """Backward of ``policy_loss_forward`` for an incoming gradient ``grad`` of the sum: grad_q (N, A), grad_weight
    (A, A), grad_bias (A,) (all written). dL/dlogit_i = grad * weights[i] * (softmax_i - onehot(labels[i]))."""
    rows, num_actions = q.shape
    grad_weight[:] = 0
    grad_bias[:] = 0
    d = np.empty(num_actions, np.float64)
    for i in range(rows):
        scale = grad * weights[i]
        for a in range(num_actions):
            d[a] = scale * (probs[i, a] - (1.0 if a == labels[i] else 0.0))
            grad_bias[a] += d[a]
            for k in range(num_actions):
                grad_weight[a, k] += d[a] * q[i, k]
        for k in range(num_actions):
            acc = 0.0
            for a in range(num_actions):
                acc += d[a] * weight[a, k]
            grad_q[i, k] = acc


# -- optimiser ----------------------------------------------------------------------------------------------------


@kernel
def rmsprop_clipped(g, offsets, ms, mom, lr, rho, mu, eps, clip):  # pragma: no cover - compiled
    """TF's ``clip_by_global_norm`` then TF1's ``ApplyRMSProp`` on flat buffers (``optim.TF1RMSProp.clipped_step``):
    g, ms, mom (N,) float32 (g is scaled in place, ms and mom updated), offsets (T+1,) int64 the parameter tensors'
    bounds in the flat buffers; lr, rho, mu, eps, clip float32 scalars. Returns the global norm before clipping.

    The global norm is TF's: the norm of the per-tensor norms, each a float64 sum of squares rounded to float32
    (the tensor path's float32 reductions agree to rounding). Then, in float32 and in the tensor path's order of
    operations: g *= clip / max(norm, clip); ms = ms rho + (1 - rho) g g; mom = mom mu + (lr g) / sqrt(ms + eps)."""
    tensors = offsets.shape[0] - 1
    total = 0.0
    for i in range(tensors):
        s = 0.0
        for j in range(offsets[i], offsets[i + 1]):
            s += np.float64(g[j]) * np.float64(g[j])
        n = np.float32(np.sqrt(s))
        total += np.float64(n) * np.float64(n)
    norm = np.float32(np.sqrt(total))
    scale = clip / (norm if norm > clip else clip)
    keep = np.float32(1.0) - rho
    for j in range(g.shape[0]):
        x = g[j] * scale
        g[j] = x
        m = ms[j] * rho + keep * x * x
        ms[j] = m
        mom[j] = mom[j] * mu + (lr * x) / np.sqrt(m + eps)  # addcdiv_: self + (value * t1) / t2
    return norm
