"""How the library's programs are compiled: :func:`jit`, ``jax.jit`` with the XLA options
that measured best for these programs.

The library's programs are wide: hundreds of small fusions (6×6 products, special
functions, scans), and on a CPU most of a first call is LLVM compiling those fusions.
XLA:CPU's loop emitters, the ones before its MLIR fusion emitters, compile them in about
half the time and run them no slower (jaxlib 0.9.2, this project's 2-core CPU, float64,
A/B in one process: ``pass_probability`` of 1024 plans 14.6 against 25.7 s to compile,
0.90× the run time; ``propagate`` 1.6 against 3.2 s, 0.83×; results equal to 7·10⁻¹⁶;
``benchmarks/README.md``). So where the installed jaxlib still has that choice
(``xla_cpu_use_fusion_emitters``, removed by 0.12), :func:`jit` takes it.

The option is a field of XLA's ``DebugOptions``, read only by the CPU compiler; other
backends ignore it. Later jaxlibs get no options (an unknown option is an error there).
Programs that a user's own ``jax.jit`` encloses are compiled with that jit's options:
the inner jit is inlined.
"""

from __future__ import annotations

import functools

import jax
import jaxlib


def _version(text):
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def compiler_options_for(version) -> dict:
    """The XLA options for a jaxlib ``version`` (a string such as ``"0.9.2"``)."""
    # The loop emitters can be chosen up to 0.9.x (0.10.x is excluded by our
    # requirements; 0.12.1 no longer knows the option).
    if _version(version) < (0, 10, 0):
        return {"xla_cpu_use_fusion_emitters": False}
    return {}


#: The options :func:`jit` passes to ``jax.jit`` with the installed jaxlib.
COMPILER_OPTIONS = compiler_options_for(jaxlib.__version__)

#: Options added (``Lowered.compile(compiler_options=...)``) for a program that is cheap
#: to run and dear to compile: no LLVM optimisation (``xla_backend_optimization_level``,
#: a ``DebugOptions`` field of every XLA backend). Used for the single-start tuner's
#: estimator gradient where it is small (:func:`._tune._compile_single_start`: a wall's
#: compiled in 2.3 against 4.2 s and ran 6 against 2.6 ms a call, of the 20-30 ms of the
#: tuner's whole call). Not for the library's main programs: the moments' ran 4.5-5×
#: slower so.
QUICK_COMPILE_OPTIONS = {"xla_backend_optimization_level": 0}


def jit(fun=None, **kwargs):
    """``jax.jit(fun, **kwargs)``, compiled with :data:`COMPILER_OPTIONS` where JAX allows
    it; usable as a decorator, bare or through ``functools.partial(jit, ...)``.

    JAX takes compiler options only for a program compiled on its own, so a call whose
    arguments include a tracer (under a user's ``jax.jit``, ``jax.grad`` or ``jax.vmap``)
    goes to the plain ``jax.jit`` of ``fun``; there the enclosing program's options hold
    (``XLA_FLAGS``, see the README)."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _Jitted(fun, kwargs)


class _Jitted:
    """Two ``jax.jit`` of one function, with and without the options; see :func:`jit`."""

    def __init__(self, fun, kwargs):
        self._plain = jax.jit(fun, **kwargs)
        self._tuned = (jax.jit(fun, compiler_options=dict(COMPILER_OPTIONS), **kwargs)
                       if COMPILER_OPTIONS else self._plain)
        functools.update_wrapper(self, fun)

    def __call__(self, *args, **kwargs):
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs)))
        return (self._plain if traced else self._tuned)(*args, **kwargs)

    def __getattr__(self, name):
        # ``lower``, ``trace``, ``eval_shape``, ...: those of the version with the options.
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._tuned, name)

    def _cache_size(self):
        """Compiled programs held, both versions together."""
        size = self._plain._cache_size()
        return size + (self._tuned._cache_size() if self._tuned is not self._plain else 0)
