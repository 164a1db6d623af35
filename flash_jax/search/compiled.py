"""One jitted function per backend kind: CPU compiler options only on CPU.

``xla_cpu_prefer_vector_width=512`` makes XLA:CPU use 512-bit vectors where
the CPU has them (the measured gain: ``experiments/results/search_notes.md``); other backends
reject CPU options, so they get the plain ``jax.jit``. Every program of the
search engine goes through :class:`Compiled`; nothing else passes compiler
options.
"""

from __future__ import annotations

import jax

CPU_OPTIONS = {"xla_cpu_prefer_vector_width": 512}


class Compiled:
    """``fn`` jitted twice: with :data:`CPU_OPTIONS`, and plain for other backends.

    Call it with ``on_cpu=`` (see :func:`on_cpu`); the static argument names
    and the donated ones (``donate``: their buffers are reused for the
    outputs, the caller's arrays become invalid) are given once here.
    """

    def __init__(self, fn, static=(), *, donate=()):
        kw = {"static_argnames": static, "donate_argnames": donate}
        self.cpu = jax.jit(fn, compiler_options=CPU_OPTIONS, **kw)
        self.other = jax.jit(fn, **kw)

    def __call__(self, *args, on_cpu: bool, **kwargs):
        return (self.cpu if on_cpu else self.other)(*args, **kwargs)


def on_cpu(array) -> bool:
    """Whether ``array`` lives on CPU devices only."""
    return {d.platform for d in array.devices()} == {"cpu"}


def default_on_cpu() -> bool:
    """Whether new arrays go to a CPU device (the default backend is CPU)."""
    return jax.default_backend() == "cpu"
