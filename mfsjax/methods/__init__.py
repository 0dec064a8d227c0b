"""Training methods as registered objects: a `Method` says how a cycle explores (its config
checks, its exploration state and that state's sharding, what it records for resume, its cycle
and, optionally, its device epoch); SAC's updates, the evaluation and the host loop are shared
(`mfsjax.train`), which never tests a method's name.

Adding a method is one module and one `register` call: sac, mfs and expert are the examples
(`mfsjax.methods.sac`, `mfsjax.methods.mfs`).
"""

from __future__ import annotations

from mfsjax.methods.base import EpochOutputs, Explorer, Method

_REGISTRY: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Make `method` trainable as TrainConfig(method=method.name); a name taken is refused."""
    if not (isinstance(method.name, str) and method.name):
        raise ValueError(f"a method's name must be a non-empty str, not {method.name!r}")
    if method.name in _REGISTRY and _REGISTRY[method.name] is not method:
        raise ValueError(f"a method named {method.name!r} is registered already")
    _REGISTRY[method.name] = method
    return method


def unregister(name: str) -> None:
    """Forget the method registered as `name` (a test's own method, once it is done)."""
    _REGISTRY.pop(name, None)


def get(name: str) -> Method:
    """The method registered as `name`."""
    return _REGISTRY[name]


def names() -> tuple[str, ...]:
    """The registered methods' names, in registration order."""
    return tuple(_REGISTRY)


from mfsjax.methods.mfs import MFS, Expert  # noqa: E402 - the built-in methods
from mfsjax.methods.sac import SAC  # noqa: E402

register(SAC())
register(MFS())
register(Expert())

__all__ = ["MFS", "SAC", "EpochOutputs", "Expert", "Explorer", "Method", "get", "names",
           "register", "unregister"]
