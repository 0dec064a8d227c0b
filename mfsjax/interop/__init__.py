"""Adapters that put the navigation environment behind other libraries' interfaces.

Each submodule imports its library, which is an optional extra (`pip install -e ".[jaxmarl]"`
for `mfsjax.interop.jaxmarl`); importing `mfsjax` or this package imports none of them.
"""
