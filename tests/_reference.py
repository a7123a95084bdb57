"""Independent references: numpy/scipy/python-control code that shares nothing with the
library, written from the paper's equations (Greytak & Hover, ICRA 2009)."""

import numpy as np
import scipy.integrate
import scipy.linalg


def a0_d_w(vehicle, vel):
    a = np.asarray(vehicle.damping)
    b = np.asarray(vehicle.input_matrix)
    k = np.asarray(vehicle.gains)
    u, v, r = vel
    s_nu = np.array([[0, -r, 0], [r, 0, 0], [-v, u, 0]], float)
    a0 = np.zeros((6, 6))
    a0[:3, :3] = a - b @ k[:, :3]
    a0[:3, 3:] = -b @ k[:, 3:]
    a0[3:, :3] = np.eye(3)
    a0[3:, 3:] = s_nu.T
    d = np.zeros(6)
    d[:3] = (a - b @ np.asarray(vehicle.feedforward_inverse) @ np.asarray(vehicle.model_damping)) @ np.asarray(vel)
    w = np.zeros((6, 6))
    w[:3, :3] = np.asarray(vehicle.noise)
    return a0, d, w


def _jump(vel_prev, vel_next):
    j = np.zeros(6)
    j[:3] = np.asarray(vel_next) - np.asarray(vel_prev)
    return j


def ode_moments(vehicle, velocities, durations, times, mean0=None, cov0=None,
                rtol=1e-11, atol=1e-18):
    """Integrate the mean and variance ODEs (40), (32) with solve_ivp, maneuver by
    maneuver, applying (44)-(45) between them. Returns mean (K, 6), cov (K, 6, 6)."""
    velocities = np.asarray(velocities, float)
    durations = np.asarray(durations, float)
    times = np.asarray(times, float)
    mean = np.zeros(6) if mean0 is None else np.asarray(mean0, float)
    cov = np.zeros((6, 6)) if cov0 is None else np.asarray(cov0, float)
    out_m = np.full((len(times), 6), np.nan)
    out_c = np.full((len(times), 6, 6), np.nan)
    start = 0.0
    for j, (vel, dur) in enumerate(zip(velocities, durations)):
        a0, d, w = a0_d_w(vehicle, vel)
        end = start + dur

        def rhs(t, y):
            e = y[:6]
            s = y[6:].reshape(6, 6)
            return np.concatenate([a0 @ e + d, (a0 @ s + s @ a0.T + w).ravel()])

        # Left limits on boundaries; the last maneuver takes the plan's end (up to
        # rounding of the times).
        last = j + 1 == len(durations)
        hi = (times <= end) | (last & (times <= end * (1 + 1e-12)))
        sel = ((times >= start) if j == 0 else (times > start)) & hi
        y0 = np.concatenate([mean, cov.ravel()])
        if dur > 0:
            t_eval = np.clip(np.sort(times[sel] - start), 0.0, dur)
            sol = scipy.integrate.solve_ivp(rhs, (0.0, dur), y0, method="DOP853",
                                            t_eval=np.unique(np.concatenate([t_eval, [dur]])),
                                            rtol=rtol, atol=atol)
            assert sol.success, sol.message
            for i in np.nonzero(sel)[0]:
                col = np.argmin(np.abs(sol.t - (times[i] - start)))
                out_m[i] = sol.y[:6, col]
                out_c[i] = sol.y[6:, col].reshape(6, 6)
            yend = sol.y[:, -1]
        else:
            for i in np.nonzero(sel)[0]:
                out_m[i], out_c[i] = mean, cov
            yend = y0
        mean = yend[:6].copy()
        cov = yend[6:].reshape(6, 6).copy()
        if j + 1 < len(durations):
            mean = mean - _jump(vel, velocities[j + 1])
        start = end
    return out_m, out_c


def expm_step(a0, d, w, tau):
    """One maneuver by scipy.linalg.expm: augmented matrix for the mean, Van Loan for Q."""
    n = a0.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = a0
    aug[:n, n] = d
    e = scipy.linalg.expm(aug * tau)
    vl = np.block([[-a0, w], [np.zeros((n, n)), a0.T]])
    f = scipy.linalg.expm(vl * tau)
    phi = e[:n, :n]
    q = f[n:, n:].T @ f[:n, n:]
    return phi, e[:n, n], 0.5 * (q + q.T)


def y2y1_cov(a0, w, cov0, tau):
    """The paper's (33)-(35): Σ₀(τ) = Y₂ Y₁⁻¹ with Y = e^{Mτ} [I; Σ₀(0)]."""
    n = a0.shape[0]
    m = np.block([[-a0.T, np.zeros((n, n))], [w, a0]])
    y = scipy.linalg.expm(m * tau) @ np.vstack([np.eye(n), cov0])
    return y[n:] @ np.linalg.inv(y[:n])


def expm_loop_final(vehicle, velocities, durations, mean0=None, cov0=None):
    """Final-time moments by an expm loop over maneuvers (the benchmark's scipy baseline
    in its most accurate form)."""
    mean = np.zeros(6) if mean0 is None else np.asarray(mean0, float)
    cov = np.zeros((6, 6)) if cov0 is None else np.asarray(cov0, float)
    for j, (vel, dur) in enumerate(zip(velocities, durations)):
        a0, d, w = a0_d_w(vehicle, vel)
        phi, g, q = expm_step(a0, d, w, dur)
        mean = phi @ mean + g
        cov = phi @ cov @ phi.T + q
        if j + 1 < len(durations):
            mean = mean - _jump(vel, velocities[j + 1])
    return mean, cov


def _seg_intersect(p0, p1, a, b):
    """Closed-segment intersection of pieces p0→p1 (S, 2) with the edge a→b (2,)."""
    def orient(o, x, y):
        return (x[..., 0] - o[..., 0]) * (y[..., 1] - o[..., 1]) \
            - (x[..., 1] - o[..., 1]) * (y[..., 0] - o[..., 0])
    o1, o2 = orient(a, b, p0), orient(a, b, p1)
    o3, o4 = orient(p0, p1, a), orient(p0, p1, b)
    return (o1 * o2 <= 0) & (o3 * o4 <= 0)


def linear_pass_mc(vehicle, velocities, durations, obstacles, num_samples, dt, seed,
                   chunk=20000):
    """Monte Carlo of the **linearised** error SDE (40), discretised exactly per step
    (scipy expm / Van Loan), mapped to the global plane with the exact reference pose
    (integrated here by its own closed form), counting paths that touch an obstacle
    between steps. ``obstacles``: list of ("segment", a, b) or ("polygon", V×2 CCW or
    CW). Returns (fraction passing, its standard error)."""
    rng = np.random.default_rng(seed)
    velocities = np.asarray(velocities, float)
    durations = np.asarray(durations, float)
    steps = []  # (phi, g, root, nu_r, jump-after) per step
    pose = np.zeros(3)
    poses = [pose.copy()]
    for j, (vel, dur) in enumerate(zip(velocities, durations)):
        if dur <= 0:
            continue
        n = max(1, int(np.ceil(dur / dt - 1e-9)))
        h = dur / n
        a0, d, w = a0_d_w(vehicle, vel)
        phi, g, q = expm_step(a0, d, w, h)
        lam, vec = np.linalg.eigh(q)
        root = vec * np.sqrt(np.maximum(lam, 0.0))
        u, v, r = vel
        for i in range(n):
            # Exact arc over h from the current pose.
            if abs(r) > 1e-12:
                dx = (u * np.sin(r * h) - v * (1 - np.cos(r * h))) / r
                dy = (u * (1 - np.cos(r * h)) + v * np.sin(r * h)) / r
            else:
                dx, dy = u * h, v * h
            c, s = np.cos(pose[2]), np.sin(pose[2])
            pose = pose + np.array([c * dx - s * dy, s * dx + c * dy, r * h])
            poses.append(pose.copy())
            jump = (i == n - 1) and j + 1 < len(durations)
            nxt = velocities[j + 1] if jump else vel
            steps.append((phi, g, root, np.concatenate([nxt - vel, np.zeros(3)]) if jump
                          else np.zeros(6)))
    poses = np.array(poses)
    segs = []
    for ob in obstacles:
        if ob[0] == "segment":
            segs.append((np.asarray(ob[1], float), np.asarray(ob[2], float)))
        else:
            verts = np.asarray(ob[1], float)
            for k in range(len(verts)):
                segs.append((verts[k], verts[(k + 1) % len(verts)]))
    passed = 0
    for start in range(0, num_samples, chunk):
        s_n = min(chunk, num_samples - start)
        e = np.zeros((s_n, 6))
        hit = np.zeros(s_n, bool)

        def position(e, k):
            c, s = np.cos(poses[k, 2]), np.sin(poses[k, 2])
            x, y = e[:, 3], e[:, 4]
            return poses[k, :2] + np.stack([c * x - s * y, s * x + c * y], -1)

        p_prev = position(e, 0)
        for ob in obstacles:  # a start inside a polygon is a hit
            if ob[0] == "polygon":
                verts = np.asarray(ob[1], float)
                cr = [(verts[(k + 1) % len(verts)] - verts[k]) for k in range(len(verts))]
                sides = np.stack([c_[0] * (p_prev[:, 1] - verts[k][1])
                                  - c_[1] * (p_prev[:, 0] - verts[k][0])
                                  for k, c_ in enumerate(cr)], -1)
                hit |= np.all(sides >= 0, -1) | np.all(sides <= 0, -1)
        for k, (phi, g, root, jump) in enumerate(steps):
            e = e @ phi.T + g + rng.standard_normal((s_n, 6)) @ root.T
            p = position(e, k + 1)
            for a, b in segs:
                hit |= _seg_intersect(p_prev, p, a, b)
            e = e - jump
            p_prev = p
        passed += int(np.sum(~hit))
    frac = passed / num_samples
    return frac, np.sqrt(max(frac * (1 - frac), 1.0 / num_samples) / num_samples)


def local_drift_np(vehicle, vel, e):
    """The nonlinear reference-local error dynamics, written out by hand from (1)-(2),
    (11)-(12): ν̇_e = aν + bτ, ε̇_xy = R(ψ_e)(ν_r + ν_e)_xy − ν_r,xy − r_r E ε, ψ̇_e = r_e."""
    a = np.asarray(vehicle.damping)
    b = np.asarray(vehicle.input_matrix)
    k = np.asarray(vehicle.gains)
    b_inv = np.asarray(vehicle.feedforward_inverse)
    a_hat = np.asarray(vehicle.model_damping)
    vel = np.asarray(vel, float)
    nu = vel + e[:3]
    tau = -k[:, :3] @ e[:3] - k[:, 3:] @ e[3:] - b_inv @ (a_hat @ vel)
    c, s = np.cos(e[5]), np.sin(e[5])
    over_ground = np.array([c * nu[0] - s * nu[1], s * nu[0] + c * nu[1]])
    pos = over_ground - vel[:2] - vel[2] * np.array([-e[4], e[3]])
    return np.concatenate([a @ nu + b @ tau, pos, [e[2]]])


def ekf_ode_moments(vehicle, velocities, durations, times, rtol=1e-10, atol=1e-14,
                    sigma=False, third=False):
    """The extended moment ODEs integrated with solve_ivp, maneuver by maneuver with
    (44)-(45): the noise-free path ṁ = F(m); about the mean μ = m + δ (by default, the
    third-moment closure)

        δ̇ = A(μ)δ + c,                 c = ½ tr(∂²F(μ)Σ)
        Σ̇ = (A + ΔA)Σ + Σ(A + ΔA)ᵀ + W + G + Gᵀ,   ΔA = ½ ∂³F(μ):Σ,  G = ½ ∂²F(μ):κ
        κ̇ = Sym₃(A κ + ∂²F(μ) Σ Σ)

    with ``A`` by central differences of :func:`local_drift_np` (h = 1e-6), ``∂²F`` and
    ``∂³F`` by hand (for a :class:`Vehicle`, whose only curvature is the kinematics'),
    and ``c`` by central second differences at √3 along the columns of numpy's Cholesky
    factor of Σ (the library's rule). With ``sigma``, the statistical linearisation instead:
    the noise-free path's Jacobian averaged over the 12 points ``m ± √(6 λᵢ) vᵢ`` on Σ's
    principal axes, ``c`` at ``m``, and no third moments. ``times`` sorted. Returns the
    mean ``m + δ`` (K, 6), and the covariance; with ``third``, also the third central
    moments κ (K, 6, 6, 6)."""
    w = np.zeros((6, 6))
    w[:3, :3] = np.asarray(vehicle.noise)
    velocities = np.asarray(velocities, float)
    durations = np.asarray(durations, float)
    times = np.asarray(times, float)
    mean, cov, delta, kappa = np.zeros(6), np.zeros((6, 6)), np.zeros(6), np.zeros(216)
    out_m, out_c = np.full((len(times), 6), np.nan), np.full((len(times), 6, 6), np.nan)
    out_k = np.full((len(times), 6, 6, 6), np.nan)
    start = 0.0
    k = np.sqrt(3.0)
    for j, (vel, dur) in enumerate(zip(velocities, durations)):
        def drift(e, vel=vel):
            return local_drift_np(vehicle, vel, e)

        def jac(e, h=1e-6, drift=drift):
            cols = [(drift(e + h * np.eye(6)[i]) - drift(e - h * np.eye(6)[i])) / (2 * h)
                    for i in range(6)]
            return np.stack(cols, 1)

        def derivatives(e, vel=vel):
            """∂²F and ∂³F (output first), by hand: the velocity errors' dynamics are
            linear, and the kinematics' only curvature is R(ψ_e)(ν_r + ν_e)."""
            n0, n1 = vel[0] + e[0], vel[1] + e[1]
            c, s_ = np.cos(e[5]), np.sin(e[5])
            h2, h3 = np.zeros((6, 6, 6)), np.zeros((6, 6, 6, 6))
            for row, (pp, d0, d1) in ((3, (-c * n0 + s_ * n1, -s_, -c)),
                                      (4, (-s_ * n0 - c * n1, c, -s_))):
                h2[row, 5, 5] = pp
                h2[row, 0, 5] = h2[row, 5, 0] = d0
                h2[row, 1, 5] = h2[row, 5, 1] = d1
            # ∂³: ∂ψ³ and ∂ψ²∂n (and permutations)
            for row, (ppp, dd0, dd1) in ((3, (s_ * n0 + c * n1, -c, s_)),
                                         (4, (-c * n0 + s_ * n1, -s_, -c))):
                h3[row, 5, 5, 5] = ppp
                for i, v in ((0, dd0), (1, dd1)):
                    h3[row, i, 5, 5] = h3[row, 5, i, 5] = h3[row, 5, 5, i] = v
            return h2, h3

        def rhs(t, y, drift=drift, jac=jac, derivatives=derivatives):
            e, s, dl, kp = y[:6], y[6:42].reshape(6, 6), y[42:48], y[48:].reshape(6, 6, 6)
            s = 0.5 * (s + s.T)
            lam, vec = np.linalg.eigh(s)
            lam = np.maximum(lam, 0.0)
            # Cholesky columns for the differences; where Σ is not yet positive definite
            # (t ≈ 0) its eigen-root instead, with the same limit there (c ≈ 0).
            try:
                cols = np.linalg.cholesky(s).T
            except np.linalg.LinAlgError:
                cols = (vec * np.sqrt(lam)).T
            about = e if sigma else e + dl
            f_mu = drift(about)
            curv = sum(drift(about + k * c_) - 2 * f_mu + drift(about - k * c_)
                       for c_ in cols) / (2 * k**2)
            if sigma:
                root = (vec * np.sqrt(6 * lam)).T
                a = np.mean([jac(p) for p in np.concatenate([e + root, e - root])], 0)
                ds = a @ s + s @ a.T + w
                dk = np.zeros(216)
            else:
                a = jac(about)
                hs, h3 = derivatives(about)
                da = 0.5 * np.einsum("iade,de->ia", h3, s)
                g = 0.5 * np.einsum("ide,deb->ib", hs, kp)
                ds = (a + da) @ s + s @ (a + da).T + w + g + g.T
                src = np.einsum("ad,dbc->abc", a, kp) + np.einsum("ade,db,ec->abc", hs, s, s)
                dk = (src + np.transpose(src, (1, 0, 2)) + np.transpose(src, (2, 1, 0))).ravel()
            return np.concatenate([drift(e), ds.ravel(), a @ dl + curv, dk])

        end = start + dur
        sel = ((times >= start) if j == 0 else (times > start)) & (times <= end)
        if dur > 0:
            sol = scipy.integrate.solve_ivp(
                rhs, (0.0, dur), np.concatenate([mean, cov.ravel(), delta, kappa]),
                method="DOP853", rtol=rtol, atol=atol,
                t_eval=np.unique(np.concatenate([times[sel] - start, [dur]])))
            assert sol.success, sol.message
            for i in np.nonzero(sel)[0]:
                col = np.argmin(np.abs(sol.t - (times[i] - start)))
                out_m[i] = sol.y[:6, col] + sol.y[42:48, col]
                out_c[i] = sol.y[6:42, col].reshape(6, 6)
                out_k[i] = sol.y[48:, col].reshape(6, 6, 6)
            mean, cov = sol.y[:6, -1].copy(), sol.y[6:42, -1].reshape(6, 6).copy()
            delta, kappa = sol.y[42:48, -1].copy(), sol.y[48:, -1].copy()
        if j + 1 < len(durations):
            mean = mean - _jump(vel, velocities[j + 1])
        start = end
    return (out_m, out_c, out_k) if third else (out_m, out_c)


def edgeworth_crossing_rate(m, p, k3, a, u, n, length, sign, nodes=80):
    """Rice's intensity of crossings of the segment ``a + τu``, ``0 <= τ <= length``, in
    the direction ``sign`` of ``ṡ = n·ṗ``, under the one-term Edgeworth density of
    ``x = (s, τ, ṡ)``: ``E[δ(s) (sign ṡ)⁺ 1{τ in span}]`` by brute force, a product
    Gauss-Legendre rule over τ in the span and ṡ over ±12 conditional standard
    deviations on the counted side, the density written out with the Hermite tensors
    in the precision ``Λ = C⁻¹``: ``He_ijk = z_i z_j z_k − z_i Λ_jk − z_j Λ_ik − z_k Λ_ij``,
    ``z = Λ(x − μ)``. ``m`` (4,), ``p`` (4, 4), ``k3`` (4, 4, 4): the moments and third
    cumulants of ``(p, ṗ)``. Returns ``(Gaussian, Edgeworth)``."""
    rows = np.array([[n[0], n[1], 0, 0], [u[0], u[1], 0, 0], [0, 0, n[0], n[1]]])
    mu = rows @ m - np.array([n @ a, u @ a, 0.0])
    c = rows @ p @ rows.T
    kx = np.einsum("ai,bj,ck,ijk->abc", rows, rows, rows, k3)
    lam = np.linalg.inv(c)
    x_t, w_t = np.polynomial.legendre.leggauss(nodes)
    tau, w_tau = 0.5 * length * (x_t + 1), 0.5 * length * w_t
    gain = c[1:, 0] / c[0, 0]
    m2 = mu[1:] - gain * mu[0]
    c2 = c[1:, 1:] - np.outer(gain, c[0, 1:])
    md = m2[1] + c2[0, 1] / c2[0, 0] * (tau - m2[0])
    sd = np.sqrt(c2[1, 1] - c2[0, 1] ** 2 / c2[0, 0])
    if sign < 0:
        lo, hi = md - 12 * sd, np.minimum(md + 12 * sd, 0.0)
    else:
        lo, hi = np.maximum(md - 12 * sd, 0.0), md + 12 * sd
    live = hi > lo
    half = 0.5 * (hi - lo)
    sdot = lo[:, None] + half[:, None] * (x_t[None] + 1)
    w = w_tau[:, None] * half[:, None] * w_t[None] * np.abs(sdot) * live[:, None]
    x = np.stack([np.zeros_like(sdot), np.broadcast_to(tau[:, None], sdot.shape), sdot], -1)
    dx = x - mu
    z = dx @ lam
    phi = np.exp(-0.5 * np.einsum("...i,...i", dx, z)) / np.sqrt(
        (2 * np.pi) ** 3 * np.linalg.det(c))
    he = (np.einsum("...i,...j,...k->...ijk", z, z, z) - np.einsum("...i,jk->...ijk", z, lam)
          - np.einsum("...j,ik->...ijk", z, lam) - np.einsum("...k,ij->...ijk", z, lam))
    corr = np.einsum("ijk,...ijk->...", kx, he) / 6.0
    return float(np.sum(w * phi)), float(np.sum(w * phi * (1.0 + corr)))
