"""engine"""

# Lazy exports: importing nlimb.engine stays cheap and needs no pxr/meshcat until used.
_LAZY = {"export_usd": ".usd"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
