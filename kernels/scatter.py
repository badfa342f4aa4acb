"""Row scatters and gathers for in-place design swaps.

New designs' rows are uploaded once into a device-resident design table; a swap then gathers
table rows into the chosen envs' slots, so no other env's data moves and nothing crosses the
host but the new designs and the slot indices.
"""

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


@wp.kernel
def gather_env_columns(table: wp.array2d(dtype=Any), slots: wp.array(dtype=wp.int32), env_ids: wp.array(dtype=wp.int32), dst: wp.array2d(dtype=Any)):
    """dst[j, env_ids[i]] = table[slots[i], j]: design-table rows into slot-major env columns."""
    i, j = wp.tid()
    dst[j, env_ids[i]] = table[slots[i], j]


@wp.kernel
def gather_env_rows(table: wp.array2d(dtype=Any), slots: wp.array(dtype=wp.int32), env_ids: wp.array(dtype=wp.int32), dst: wp.array2d(dtype=Any)):
    """dst[env_ids[i], j] = table[slots[i], j]: design-table rows into env-major rows."""
    i, j = wp.tid()
    dst[env_ids[i], j] = table[slots[i], j]


@wp.kernel
def gather_env_values(table: wp.array(dtype=Any), slots: wp.array(dtype=wp.int32), env_ids: wp.array(dtype=wp.int32), dst: wp.array(dtype=Any)):
    """dst[env_ids[i]] = table[slots[i]] for per-env values."""
    i = wp.tid()
    dst[env_ids[i]] = table[slots[i]]


# Declare every dtype the packed model uses up front, so the module compiles once.
_SLOT_DTYPES = (wp.int32, wp.float32, wp.bool, wp.vec3, wp.quat, wp.mat33)
for _dtype in _SLOT_DTYPES:
    for _kernel in (scatter_env_rows, scatter_env_columns):
        wp.overload(_kernel, {"src": wp.array2d(dtype=_dtype), "env_ids": wp.array(dtype=wp.int32), "dst": wp.array2d(dtype=_dtype)})
    wp.overload(scatter_env_values, {"src": wp.array(dtype=_dtype), "env_ids": wp.array(dtype=wp.int32), "dst": wp.array(dtype=_dtype)})
    for _kernel in (gather_env_columns, gather_env_rows):
        wp.overload(_kernel, {"table": wp.array2d(dtype=_dtype), "slots": wp.array(dtype=wp.int32),
                              "env_ids": wp.array(dtype=wp.int32), "dst": wp.array2d(dtype=_dtype)})
    wp.overload(gather_env_values, {"table": wp.array(dtype=_dtype), "slots": wp.array(dtype=wp.int32),
                                    "env_ids": wp.array(dtype=wp.int32), "dst": wp.array(dtype=_dtype)})
