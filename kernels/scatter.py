"""Row scatters for in-place design swaps: new designs' rows go to their envs, nothing else moves."""

from typing import Any

import warp as wp


@wp.kernel
def scatter_env_rows(src: wp.array2d(dtype=Any), env_ids: wp.array(dtype=wp.int32), dst: wp.array2d(dtype=Any)):
    """dst[env_ids[i], j] = src[i, j] for env-major arrays (env, slot)."""
    i, j = wp.tid()
    dst[env_ids[i], j] = src[i, j]


@wp.kernel
def scatter_env_columns(src: wp.array2d(dtype=Any), env_ids: wp.array(dtype=wp.int32), dst: wp.array2d(dtype=Any)):
    """dst[j, env_ids[i]] = src[i, j] for slot-major arrays (slot, env)."""
    i, j = wp.tid()
    dst[j, env_ids[i]] = src[i, j]


@wp.kernel
def scatter_env_values(src: wp.array(dtype=Any), env_ids: wp.array(dtype=wp.int32), dst: wp.array(dtype=Any)):
    """dst[env_ids[i]] = src[i] for per-env arrays."""
    i = wp.tid()
    dst[env_ids[i]] = src[i]


# Declare every dtype the packed model uses up front, so the module compiles once.
_SLOT_DTYPES = (wp.int32, wp.float32, wp.bool, wp.vec3, wp.quat, wp.mat33)
for _dtype in _SLOT_DTYPES:
    for _kernel in (scatter_env_rows, scatter_env_columns):
        wp.overload(_kernel, {"src": wp.array2d(dtype=_dtype), "env_ids": wp.array(dtype=wp.int32), "dst": wp.array2d(dtype=_dtype)})
    wp.overload(scatter_env_values, {"src": wp.array(dtype=_dtype), "env_ids": wp.array(dtype=wp.int32), "dst": wp.array(dtype=_dtype)})
