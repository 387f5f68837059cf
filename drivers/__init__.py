"""Gateway drivers: the executive's DriveNetwork interface and its CiA 402 CST implementation.

``drivers.cia402`` (constants, state machine) imports nothing heavy; the rest is loaded on
first use: ``drivers.open_network``, ``drivers.make_bus``, ``drivers.Cia402CstNetwork``,
``drivers.DriveNetwork``, ``drivers.DriveFault``.
"""
from __future__ import annotations

_EXPORTS = {
    "DriveNetwork": "base", "DriveFault": "base", "Mode": "base",
    "Cia402CstNetwork": "canopen_cst", "DriveConfigMismatch": "canopen_cst",
    "make_bus": "canopen_cst", "open_network": "canopen_cst",
    "SdoClient": "sdo", "SdoAbort": "sdo", "SdoTimeout": "sdo",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
