"""Float32 matrix products on slices of flat buffers, for kernels: SciPy's BLAS sgemm by pointer.

numba's ``np.dot`` takes an array for each operand. In the GS iterations' small products
(ffloop.ff.gs_kernels) the views cut from the work buffers for it cost reference counting, an
atomic add and subtract each, and a reshape check per call: about a tenth of the iterations'
time (docs/performance.md). :func:`product` takes a buffer and an offset for each operand
instead and makes the call numba makes for ``np.dot`` on C-contiguous arrays, so the bits
are the same. The routine is SciPy's (``scipy.linalg.cython_blas``, as numba's own), linked by
name, so kernels that call it still load from numba's cache.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import Any

import llvmlite.binding as llvm  # type: ignore[import-untyped]
import numpy as np
import scipy.linalg.cython_blas as cython_blas
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core.base import BaseContext
from numba.core.typing import Context, Signature
from numba.extending import intrinsic

__all__ = ["product"]

SYMBOL = "ffloop_cython_blas_sgemm"


def _register() -> None:
    """Give LLVM's linker the address of SciPy's sgemm under :data:`SYMBOL`."""
    capsule = cython_blas.__pyx_capi__["sgemm"]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype = ctypes.c_void_p
    get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    llvm.add_symbol(SYMBOL, get_pointer(capsule, get_name(capsule)))


_register()


def _is_buffer(ty: types.Type) -> bool:
    return isinstance(ty, types.Array) and ty.dtype == types.float32 and ty.layout == "C"


@intrinsic
def _sgemm(
    typingctx: Context,
    a: types.Type,
    a_at: types.Type,
    b: types.Type,
    b_at: types.Type,
    c: types.Type,
    c_at: types.Type,
    m: types.Type,
    k: types.Type,
    n: types.Type,
) -> tuple[Signature, Callable[[BaseContext, Any, Signature, Any], Any]] | None:
    """c[c_at:] = a[a_at:] (m x k) @ b[b_at:] (k x n), row-major, unchecked (see product)."""
    if not (_is_buffer(a) and _is_buffer(b) and _is_buffer(c)):
        return None
    i = types.intp
    sig = types.void(a, i, b, i, c, i, i, i, i)

    # builder, args and the values are llvmlite's IR objects (llvmlite has no type hints).
    def codegen(context: BaseContext, builder: Any, signature: Signature, args: Any) -> Any:
        a_v, a_off, b_v, b_off, c_v, c_off, m_v, k_v, n_v = args
        a_ty, _, b_ty, _, c_ty = signature.args[:5]
        voidptr = cgutils.voidptr_t
        int32, char = ir.IntType(32), ir.IntType(8)

        def at(ty: types.Array, value: Any, offset: Any) -> Any:
            data = context.make_array(ty)(context, builder, value).data
            return builder.bitcast(builder.gep(data, [offset]), voidptr)

        def slot(value: Any) -> Any:
            return builder.bitcast(cgutils.alloca_once_value(builder, value), voidptr)

        def int_slot(value: Any) -> Any:
            return slot(builder.trunc(value, int32))

        float32 = ir.FloatType()
        no_transpose = slot(ir.Constant(char, ord("n")))
        m_s, k_s, n_s = int_slot(m_v), int_slot(k_v), int_slot(n_v)
        # Column-major: C^T = B^T A^T, as numba's np.dot calls it for C-contiguous arrays.
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [voidptr] * 13), SYMBOL
        )
        builder.call(
            fn,
            [
                no_transpose,
                no_transpose,
                n_s,
                m_s,
                k_s,
                slot(ir.Constant(float32, 1.0)),
                at(b_ty, b_v, b_off),
                n_s,
                at(a_ty, a_v, a_off),
                k_s,
                slot(ir.Constant(float32, 0.0)),
                at(c_ty, c_v, c_off),
                n_s,
            ],
        )
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, nogil=True)
def product(
    a: np.ndarray,
    a_at: int,
    b: np.ndarray,
    b_at: int,
    c: np.ndarray,
    c_at: int,
    m: int,
    k: int,
    n: int,
) -> None:
    """``c`` from flat offset ``c_at`` = (``a`` from ``a_at``, m x k) @ (``b`` from ``b_at``,
    k x n), each row-major and contiguous inside its C-contiguous float32 buffer. Raises
    ValueError, writing nothing, for a product that would reach outside a buffer."""
    if m < 0 or k < 0 or n < 0 or a_at < 0 or b_at < 0 or c_at < 0:
        raise ValueError("matrix product: negative size or offset")
    if a_at + m * k > a.size or b_at + k * n > b.size or c_at + m * n > c.size:
        raise ValueError("matrix product: an operand reaches outside its buffer")
    if m == 0 or n == 0:
        return  # (sgemm refuses a leading dimension of 0)
    # numba types an intrinsic's call as its Python signature (with typingctx)
    _sgemm(a, a_at, b, b_at, c, c_at, m, k, n)  # type: ignore[call-arg, arg-type]
