"""Row scatters and gathers for in-place design swaps.

New designs' rows are uploaded once into a device-resident design table; a swap then gathers
table rows into the chosen envs' slots, so no other env's data moves and nothing crosses the
host but the new designs and the slot indices. Thread ids are (column, item), the item (an env,
or a table row) last, as in every kernel of this package.
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def scatter_env_rows(
    # Model:
    rows: wp.array(dtype=wp.int32),
    # State in:
    src_in: wp.array2d(dtype=Any),
    # State out:
    dst_out: wp.array2d(dtype=Any),
):
    """dst_out[rows[e], j] = src_in[e, j] for row-major arrays (row, column); launch (columns, n)."""
    j, e = wp.tid()
    dst_out[rows[e], j] = src_in[e, j]


@wp.kernel
def scatter_env_values(
    # Model:
    rows: wp.array(dtype=wp.int32),
    # State in:
    src_in: wp.array(dtype=Any),
    # State out:
    dst_out: wp.array(dtype=Any),
):
    """dst_out[rows[e]] = src_in[e] for per-row values; launch n."""
    e = wp.tid()
    dst_out[rows[e]] = src_in[e]


@wp.kernel
def gather_env_columns(
    # Model:
    table: wp.array2d(dtype=Any),
    slots: wp.array(dtype=wp.int32),
    env_ids: wp.array(dtype=wp.int32),
    # State out:
    dst_out: wp.array2d(dtype=Any),
):
    """dst_out[j, env_ids[e]] = table[slots[e], j]: design-table rows into env columns, of a
    slot-major array or of the transposed view of an env-major one."""
    j, e = wp.tid()
    dst_out[j, env_ids[e]] = table[slots[e], j]


@wp.kernel
def gather_env_values(
    # Model:
    table: wp.array(dtype=Any),
    slots: wp.array(dtype=wp.int32),
    env_ids: wp.array(dtype=wp.int32),
    # State out:
    dst_out: wp.array(dtype=Any),
):
    """dst_out[env_ids[e]] = table[slots[e]] for per-env values."""
    e = wp.tid()
    dst_out[env_ids[e]] = table[slots[e]]


# Declare every dtype the packed model uses up front, so the module compiles once.
_SLOT_DTYPES = (wp.int32, wp.float32, wp.bool, wp.vec3, wp.quat, wp.mat33)
for _dtype in _SLOT_DTYPES:
    wp.overload(scatter_env_rows, {"rows": wp.array(dtype=wp.int32), "src_in": wp.array2d(dtype=_dtype),
                                   "dst_out": wp.array2d(dtype=_dtype)})
    wp.overload(scatter_env_values, {"rows": wp.array(dtype=wp.int32), "src_in": wp.array(dtype=_dtype),
                                     "dst_out": wp.array(dtype=_dtype)})
    wp.overload(gather_env_columns, {"table": wp.array2d(dtype=_dtype), "slots": wp.array(dtype=wp.int32),
                                     "env_ids": wp.array(dtype=wp.int32), "dst_out": wp.array2d(dtype=_dtype)})
    wp.overload(gather_env_values, {"table": wp.array(dtype=_dtype), "slots": wp.array(dtype=wp.int32),
                                    "env_ids": wp.array(dtype=wp.int32), "dst_out": wp.array(dtype=_dtype)})
