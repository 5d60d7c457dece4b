"""Scalar rules of aten shape ops: views, slicing, joining, indexing (numpy does the shapes)."""
from __future__ import annotations

from typing import Any

import numpy as np

from .rules import _add, _dim, _full, _obj, _register, _slicer, _where3, arr, current_node
from .program import TraceError

# shape ----------------------------------------------------------------------------------------


@_register("view", "_unsafe_view", "reshape", "view_copy", "_reshape_alias", "_reshape_alias_copy")
def _h_view(a, shape, *args):
    return np.reshape(arr(a), tuple(shape))


@_register("expand", "expand_copy")
def _h_expand(a, sizes, *args, **kw):
    a = arr(a)
    lead = len(sizes) - a.ndim
    shape = [a.shape[i - lead] if s == -1 else s for i, s in enumerate(sizes)]
    return np.broadcast_to(a, tuple(shape))


@_register("unsqueeze", "unsqueeze_copy")
def _h_unsqueeze(a, dim):
    a = arr(a)
    return np.expand_dims(a, _dim(dim, a.ndim + 1))


@_register("squeeze", "squeeze_copy")
def _h_squeeze(a, dim=None):
    a = arr(a)
    dims = range(a.ndim) if dim is None else ([dim] if isinstance(dim, int) else dim)
    axes = tuple(d for d in (_dim(d, a.ndim) for d in dims) if a.ndim and a.shape[d] == 1)
    return np.squeeze(a, axis=axes) if axes else a


@_register("permute", "permute_copy")
def _h_permute(a, dims):
    a = arr(a)
    return np.transpose(a, [_dim(d, a.ndim) for d in dims])


@_register("transpose", "transpose_copy", "swapaxes", "swapdims")
def _h_transpose(a, d0, d1):
    return np.swapaxes(arr(a), d0, d1)


@_register("t", "t_copy")
def _h_t(a):
    a = arr(a)
    return a.T if a.ndim == 2 else a


@_register("movedim", "moveaxis")
def _h_movedim(a, src, dst):
    return np.moveaxis(arr(a), src, dst)


@_register("select", "select_copy")
def _h_select(a, dim, index):
    a = arr(a)
    return arr(np.take(a, index, axis=_dim(dim, a.ndim)))



@_register("slice", "slice_copy")
def _h_slice(a, dim=0, start=None, end=None, step=1):
    a = arr(a)
    return a[_slicer(a.ndim, dim, slice(start, end, step))]


@_register("narrow", "narrow_copy")
def _h_narrow(a, dim, start, length):
    return _h_slice(a, dim, start, start + length)


@_register("unbind", "unbind_copy")
def _h_unbind(a, dim=0):
    a = arr(a)
    d = _dim(dim, a.ndim)
    return [arr(np.take(a, i, axis=d)) for i in range(a.shape[d])]


@_register("split", "split_copy")
def _h_split(a, size, dim=0):
    a = arr(a)
    if isinstance(size, (list, tuple)):
        return _h_split_with_sizes(a, size, dim)
    n = a.shape[_dim(dim, a.ndim)]
    return [_h_slice(a, dim, i, i + size) for i in range(0, n, size)]


@_register("split_with_sizes", "split_with_sizes_copy")
def _h_split_with_sizes(a, sizes, dim=0):
    out, start = [], 0
    for s in sizes:
        out.append(_h_slice(a, dim, start, start + s))
        start += s
    return out


@_register("cat", "concat", "concatenate")
def _h_cat(tensors, dim=0):
    parts = [_obj(t) for t in tensors if not (arr(t).ndim == 1 and arr(t).shape[0] == 0)]
    return np.concatenate(parts, axis=_dim(dim, parts[0].ndim))


@_register("stack")
def _h_stack(tensors, dim=0):
    parts = [_obj(t) for t in tensors]
    return np.stack(parts, axis=_dim(dim, parts[0].ndim + 1))


@_register("flip")
def _h_flip(a, dims):
    return np.flip(arr(a), axis=tuple(dims))


@_register("roll")
def _h_roll(a, shifts, dims=()):
    return np.roll(arr(a), shifts, axis=tuple(dims) if dims else None)


@_register("repeat")
def _h_repeat(a, repeats):
    return np.tile(arr(a), tuple(repeats))


@_register("diagonal", "diagonal_copy")
def _h_diagonal(a, offset=0, dim1=0, dim2=1):
    return np.diagonal(arr(a), offset, dim1, dim2)


@_register("diag_embed")
def _h_diag_embed(a, offset=0, dim1=-2, dim2=-1):
    a = arr(a)
    if (offset, dim1, dim2) != (0, -2, -1):
        raise TraceError("diag_embed with non-default dims")
    n = a.shape[-1]
    out = _full((*a.shape, n), 0.0)
    for i in range(n):
        out[..., i, i] = a[..., i]
    return out


def _index_array(i: Any) -> Any:
    if i is None:
        return slice(None)
    a = arr(i)
    if a.dtype == object:
        raise TraceError("indexing with a computed (data-dependent) index")
    return a


@_register("index", "_unsafe_index")
def _h_index(a, indices):
    return arr(arr(a)[tuple(_index_array(i) for i in indices)])


@_register("index_put", "index_put_", "_unsafe_index_put")
def _h_index_put(a, indices, values, accumulate=False):
    masked = _mask_put(a, indices, values, accumulate)
    if masked is not None:
        return masked
    out = _obj(a).copy()
    key = tuple(_index_array(i) for i in indices)
    if accumulate:
        np.add.at(out, key, _obj(values))
    else:
        out[key] = _obj(values)
    return out


def _mask_put(a: Any, indices: Any, values: Any, accumulate: bool) -> np.ndarray | None:
    """``a[mask] = v`` (``+=`` when ``accumulate``) for a computed boolean ``mask`` over ``a``'s leading dims and
    one value ``v``: ``where(mask, v, a)`` (``None``: not that case)."""
    if len(indices) != 1 or indices[0] is None:
        return None
    mask, a, v = arr(indices[0]), _obj(a), _obj(values)
    if mask.dtype != object or mask.shape != a.shape[:mask.ndim]:
        return None
    if v.size != 1:
        raise TraceError("a boolean-mask assignment of a tensor of values (data-dependent count): write "
                         "torch.where(mask, values, x) instead")
    mask = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
    new = _add(a, v.reshape(())) if accumulate else np.broadcast_to(v.reshape(()), a.shape)
    return _where3(mask, new, a)


@_register("index_select")
def _h_index_select(a, dim, index):
    a = arr(a)
    return np.take(a, _index_array(index), axis=_dim(dim, a.ndim))


@_register("gather")
def _h_gather(a, dim, index, sparse_grad=False):
    a = arr(a)
    return np.take_along_axis(a, _index_array(index), axis=_dim(dim, a.ndim))


def _put(out: np.ndarray, where: tuple, src) -> None:
    """``out[where] = src``; a 0-d ``src`` into one entry stores its scalar (numpy would store the array itself)."""
    src = arr(src)
    out[where] = src[()] if src.ndim == 0 else src


@_register("select_backward")
def _h_select_backward(g, sizes, dim, index):
    out = _full(sizes, 0.0)
    _put(out, _slicer(len(sizes), dim, index), g)
    return out


@_register("slice_backward")
def _h_slice_backward(g, sizes, dim, start, end, step):
    out = _full(sizes, 0.0)
    out[_slicer(len(sizes), dim, slice(start, end, step))] = arr(g)
    return out


@_register("select_scatter")
def _h_select_scatter(a, src, dim, index):
    out = _obj(a).copy()
    _put(out, _slicer(out.ndim, dim, index), src)
    return out


@_register("slice_scatter")
def _h_slice_scatter(a, src, dim=0, start=None, end=None, step=1):
    out = _obj(a).copy()
    out[_slicer(out.ndim, dim, slice(start, end, step))] = arr(src)
    return out


# forward-mode autodiff's zeros ------------------------------------------------------------------

@_register("_new_zeros_with_same_feature_meta")
def _h_new_zeros_like_meta(a, other, *args):
    meta = current_node[-1].meta.get("val") if current_node else None
    if meta is None:
        raise TraceError("_new_zeros_with_same_feature_meta without a traced shape")
    return _full(tuple(meta.shape), 0.0)
