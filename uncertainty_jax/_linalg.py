"""Small dense linear algebra written for batches of tiny matrices.

XLA's CPU backend lowers a batched ``dot_general`` of 6x6 matrices to one library call
per matrix. Written as a broadcast multiply followed by a reduction, the same product
fuses into one vectorised loop over the batch, with no call per matrix (the measured
difference is in ``benchmarks/README.md``). Every product on the hot path therefore goes
through :func:`mm` and :func:`mv`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def mm(x, y):
    """Matrix product ``x @ y`` over leading batch axes, as a fused broadcast-reduce."""
    return jnp.sum(x[..., :, :, None] * y[..., None, :, :], axis=-2)


def mv(x, v):
    """Matrix-vector product ``x @ v`` over leading batch axes."""
    return jnp.sum(x * v[..., None, :], axis=-1)


def mtv(x, v):
    """``xᵀ v`` over leading batch axes, without forming ``xᵀ``: ``B v`` given ``Bᵀ``
    (the vector counterpart of :func:`transposed_sandwich`)."""
    return jnp.sum(x * v[..., :, None], axis=-2)


def mt(x):
    """Transpose of the last two axes."""
    return jnp.swapaxes(x, -1, -2)


def sym(x):
    """Symmetric part ``(x + xᵀ) / 2``; covariances are re-symmetrised after every update."""
    return 0.5 * (x + mt(x))


def pack_sym(x):
    """Upper triangle of symmetric ``x`` (..., n, n), row by row: (..., n(n+1)/2)."""
    n = x.shape[-1]
    return jnp.concatenate([x[..., i, i:] for i in range(n)], axis=-1)


def unpack_sym(v, n: int):
    """Inverse of :func:`pack_sym`: the symmetric (..., n, n) matrix."""
    start = [i * n - i * (i - 1) // 2 for i in range(n)]  # where row i's triangle starts
    rows = []
    for i in range(n):
        left = [v[..., start[j] + i - j, None] for j in range(i)]  # (j, i) for j < i
        rows.append(jnp.concatenate(left + [v[..., start[i]:start[i] + n - i]], axis=-1))
    return jnp.stack(rows, axis=-2)


def contract3(h, k):
    """``h ⊗ h ⊗ h κ``: each index of the third-order tensor ``k`` (..., n, n, n)
    carried by ``h`` (..., r, n), (..., r, r, r); as broadcast-reduces."""
    k = jnp.sum(h[..., :, :, None, None] * k[..., None, :, :, :], axis=-3)  # [a, j, l]
    k = jnp.sum(h[..., None, :, :, None] * k[..., :, None, :, :], axis=-2)  # [a, b, l]
    return jnp.sum(h[..., None, None, :, :] * k[..., :, :, None, :], axis=-1)


#: The distinct entries ``(a, b, c)``, ``a <= b <= c``, of a symmetric third-order tensor
#: in three dimensions, in the order of :func:`contract3_distinct`.
DISTINCT3 = ((0, 0, 0), (0, 0, 1), (0, 1, 1), (1, 1, 1), (0, 0, 2), (0, 1, 2), (1, 1, 2),
             (0, 2, 2), (1, 2, 2), (2, 2, 2))


@jax.custom_jvp
def contract3_distinct(h, k):
    """The distinct entries (..., 10) of ``contract3(h, k)`` for ``h`` (..., 3, n) and a
    symmetric ``k`` (..., n, n, n), in the order of :data:`DISTINCT3`: the same sums,
    each symmetric partial contraction once (``h_ai k_ijl`` for ``j <= l``, then
    ``h_bj`` of that for ``a <= b``), written out as products of slices, not as
    reductions over axes of length ``n``.

    Its derivative rule is written with :func:`contract3`'s few broadcast-reduces: the
    products of slices are hundreds of operations, and differentiated one by one they
    made the tuner's first call (trace and compilation of its gradient) 1.5× longer."""
    n = h.shape[-1]
    first = {(a, j, l): sum(h[..., a, i] * k[..., i, j, l] for i in range(n))
             for a in range(3) for j in range(n) for l in range(j, n)}

    def part(a, j, l):
        return first[(a, j, l) if j <= l else (a, l, j)]

    second = {(a, b, l): sum(h[..., b, j] * part(a, j, l) for j in range(n))
              for a in range(3) for b in range(a, 3) for l in range(n)}
    return jnp.stack([sum(h[..., c, l] * second[(a, b, l)] for l in range(n))
                      for a, b, c in DISTINCT3], -1)


@contract3_distinct.defjvp
def _contract3_distinct_jvp(primals, tangents):
    # d(h⊗h⊗h k) = U_abc + U_bac + U_cab + h⊗h⊗h dk, U = dh ⊗ h ⊗ h k (k symmetric).
    h, k = primals
    dh, dk = tangents
    u = jnp.sum(dh[..., :, :, None, None] * k[..., None, :, :, :], axis=-3)
    u = jnp.sum(h[..., None, :, :, None] * u[..., :, None, :, :], axis=-2)
    u = jnp.sum(h[..., None, None, :, :] * u[..., :, :, None, :], axis=-1)
    full = u + jnp.swapaxes(u, -3, -2) + jnp.moveaxis(u, -3, -1) + contract3(h, dk)
    return contract3_distinct(h, k), _distinct(full)


def _distinct(t):
    """The entries :data:`DISTINCT3` of ``t`` (..., 3, 3, 3): (..., 10)."""
    return jnp.stack([t[..., a, b, c] for a, b, c in DISTINCT3], -1)


def congruence(phi, sigma):
    """``phi @ sigma @ phiᵀ``, symmetrised."""
    return sym(mm(mm(phi, sigma), mt(phi)))


def transposed_sandwich(b_t, sigma):
    """``B Σ Bᵀ`` given ``Bᵀ``, without forming ``B``: the first product contracts the
    leading axes of ``Bᵀ`` and ``Σ``. Not re-symmetrised: for loops that keep only a
    triangle of each result (``pack_sym``), where the rounding asymmetry of the carry
    stays at rounding level under a contracting flow (the symmetrisation cost a tenth of
    the extended propagation's step)."""
    left = jnp.sum(b_t[..., :, :, None] * sigma[..., :, None, :], axis=-3)  # B Σ
    return mm(left, b_t)


def solve_lyapunov(a, c):
    """Solve ``a x + x aᵀ + c = 0`` for ``x`` by a Kronecker-product linear solve.

    Equivalent to ``scipy.linalg.solve_continuous_lyapunov(a, -c)`` and
    ``control.lyap(a, c)``. Intended for the small (n <= 12) matrices of this library:
    the linear system has n² unknowns.
    """
    n = a.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)
    # Row-major vec: vec(a x) = (a ⊗ I) vec(x), vec(x aᵀ) = (I ⊗ a) vec(x).
    op = jnp.kron(a, eye) + jnp.kron(eye, a)
    x = jnp.linalg.solve(op, -c.reshape(c.shape[:-2] + (n * n,))[..., None])
    return x.reshape(c.shape)
