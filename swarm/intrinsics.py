"""Two LLVM intrinsics for the hot kernels: a fused multiply-add and a cache prefetch.

- :func:`fma` ``(a, b, c)`` is a·b + c rounded once (``llvm.fma.f64``, an FMA instruction on
  x86-64 with FMA, the libm ``fma`` otherwise): the exact error terms of :func:`cube`.
- :func:`prefetch` ``(arr, i)`` asks the cache for the line holding ``arr[i]`` of a
  contiguous 1-D array (``llvm.prefetch``: read, keep in all levels). It is a hint: it
  never faults and changes no value, only when the data arrive.
- :func:`cube` is x³ correctly rounded, the value ``x ** 3.0`` would have if libm's ``pow``
  were correctly rounded (glibc's is off by one ulp for about 0.08 % of arguments).
"""

from __future__ import annotations

import numba as nb
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def fma(typingctx, a, b, c):
    if not all(isinstance(t, types.Float) for t in (a, b, c)):
        return None
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        args = [context.cast(builder, v, t, types.float64) for v, t in zip(args, signature.args, strict=True)]
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(d, [d, d, d]), "llvm.fma.f64")
        return builder.call(fn, args)

    return sig, codegen


@intrinsic
def prefetch(typingctx, arr, idx):
    if not (isinstance(arr, types.Array) and arr.ndim == 1 and isinstance(idx, types.Integer)):
        return None
    sig = types.void(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])  # no bounds check: a prefetch of any address is harmless
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [ptr.type, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [ptr, i32(0), i32(3), i32(1)])  # read, high locality, data cache
        return context.get_dummy_value()

    return sig, codegen


@nb.njit(cache=True, inline="always")
def cube(x):
    """x³ rounded once: x² = h + l and h·x = p + e exactly (FMA), then p + (e + l·x).

    The sum's error is below 2^-104 relative, so the result is the correctly rounded cube
    unless x³ lies that close to a rounding midpoint (tested against exact rationals).
    """
    h = x * x
    lo = fma(x, x, -h)
    p = h * x
    e = fma(h, x, -p)
    return p + (e + lo * x)
