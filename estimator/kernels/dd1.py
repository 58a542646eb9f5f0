"""DD1 filter in square-root form (Norgaard, Poulsen & Ravn 2000), paper eqs (34)-(50), h = sqrt(3).

Additive process and measurement noise with diagonal square roots S_v = diag(sq), S_w = diag(sr).
Triangularisation of compound matrices by Householder reflections (no LAPACK in the step). All work
buffers are passed in (views of ``state``); nothing is allocated.

One step, from (x_hat, S_hat) at k-1 to (x_hat, S_hat) at k:
  time update      x_bar = f(x_hat, u)                                                     (42)
                   S_xx(i,j) = (f_i(x_hat + h s_j) - f_i(x_hat - h s_j)) / 2h              (44)
                   S_bar = tri([S_xx  S_v])                                                (43), (45)
  measurement      y_bar = g(x_bar)                                                        (46)
                   S_yx(i,j) = (g_i(x_bar + h s_bar_j) - g_i(x_bar - h s_bar_j)) / 2h      (48), corrected:
                     the printed (48) mixes x_bar and x_hat; both evaluations are at x_bar
                   S_y = tri([S_yx  S_w])                                                  (47), (49)
                   P_xy = S_bar S_yx^T                                                     (50)
                   K = P_xy (S_y S_y^T)^-1                                                 (35)
                   x_hat = x_bar + K (y - y_bar)                                           (34)
                   S_hat = tri([S_bar - K S_yx   K S_w])                                   (40), square-root form
dd1_step runs time_update (42)-(45), innovation_factor (46)-(49), kalman_gain (50), (35) and correct (34), (40).
"""
import math

from numba import njit

from estimator.kernels.model import constrain, measurement, transition

INTERVAL = math.sqrt(3.0)  # h: the optimal interval for Gaussian priors (Norgaard 2000)


@njit(cache=True)
def triangularise(matrix, rows, cols):
    """In place: matrix[:rows, :cols] = [L 0] Q with L lower-triangular, diag(L) >= 0, so L L^T = M M^T.

    Householder reflections applied from the right (an LQ factorisation). L ends in matrix[:rows, :rows].
    """
    for i in range(rows):
        norm2 = 0.0
        for j in range(i, cols):
            norm2 += matrix[i, j] * matrix[i, j]
        if norm2 == 0.0:
            continue
        norm = math.sqrt(norm2)
        head = matrix[i, i]
        alpha = -norm if head >= 0.0 else norm
        v0 = head - alpha  # reflector v = [v0, matrix[i, i+1:cols]]
        vv = norm2 - head * head + v0 * v0
        for r in range(i + 1, rows):
            dot = v0 * matrix[r, i]
            for j in range(i + 1, cols):
                dot += matrix[i, j] * matrix[r, j]
            scale = 2.0 * dot / vv
            matrix[r, i] -= scale * v0
            for j in range(i + 1, cols):
                matrix[r, j] -= scale * matrix[i, j]
        matrix[i, i] = alpha
        for j in range(i + 1, cols):
            matrix[i, j] = 0.0
    for i in range(rows):  # unique factor: non-negative diagonal (flip whole columns of L)
        if matrix[i, i] < 0.0:
            for r in range(i, rows):
                matrix[r, i] = -matrix[r, i]


@njit(cache=True)
def triangularise_rank_one(matrix, n, left, right):
    """In place, O(n^2): matrix[:n, :n + 1] = [L 0], L lower-triangular, diag(L) >= 0, L L^T = A A^T, where
    A = [S 0] + left right^T, S = matrix[:n, :n] lower-triangular and matrix[:n, n] zero on entry.

    left[n], right[n + 1] (right is overwritten). The QR update of a rank-one change (Golub & Van Loan, Matrix
    Computations, 12.5.1) on the columns: Givens rotations turn right into |right| e_0 (S becomes lower
    Hessenberg), the rank-one term then lands in column 0, and a second sweep of rotations restores the triangle.
    Equal to triangularise on A (the same unique factor) to rounding, in ~2 n^2 rotations of two columns.
    """
    for c in range(n - 1, -1, -1):  # right -> |right| e_0; columns (c, c + 1) of S rotate with it
        radius = math.sqrt(right[c] * right[c] + right[c + 1] * right[c + 1])
        if radius == 0.0:
            continue
        cos = right[c] / radius
        sin = right[c + 1] / radius
        right[c] = radius
        right[c + 1] = 0.0
        for i in range(c, n):
            a = matrix[i, c]
            b = matrix[i, c + 1]
            matrix[i, c] = cos * a + sin * b
            matrix[i, c + 1] = cos * b - sin * a
    for i in range(n):  # the rank-one term, now left right[0] e_0^T
        matrix[i, 0] += left[i] * right[0]
    for c in range(n):  # zero the superdiagonal matrix[c, c + 1]; row c becomes (radius >= 0, 0)
        radius = math.sqrt(matrix[c, c] * matrix[c, c] + matrix[c, c + 1] * matrix[c, c + 1])
        if radius == 0.0:
            continue
        cos = matrix[c, c] / radius
        sin = matrix[c, c + 1] / radius
        for i in range(c + 1, n):
            a = matrix[i, c]
            b = matrix[i, c + 1]
            matrix[i, c] = cos * a + sin * b
            matrix[i, c + 1] = cos * b - sin * a
        matrix[c, c] = radius
        matrix[c, c + 1] = 0.0


@njit(cache=True)
def triangularise_diagonal(sqrt_cov, stds, appended, n):
    """In place: S -> tri([S diag(stds)]), lower-triangular with diag >= 0: S S^T + diag(stds)^2, the S_v block of
    (43)/(45) (stds <= 0 add nothing). S = sqrt_cov[:n, :n] lower-triangular with diag >= 0; work appended[n, >= n].

    One Householder reflection per row k over S's column k and the appended columns c <= k (column c of diag(stds)
    fills in only below row c): n square roots, where a Givens rotation per appended column and row takes one each.
    """
    for r in range(n):
        for c in range(n):
            appended[r, c] = 0.0
        appended[r, r] = max(stds[r], 0.0)
    for k in range(n):
        head = sqrt_cov[k, k]
        tail2 = 0.0
        for c in range(k + 1):
            tail2 += appended[k, c] * appended[k, c]
        if tail2 == 0.0:
            continue
        norm = math.sqrt(head * head + tail2)
        v0 = head + norm  # reflector v = [head + norm, appended[k, :k + 1]]: row k -> (-norm, 0, ..., 0)
        vv = v0 * v0 + tail2
        for r in range(k + 1, n):
            dot = v0 * sqrt_cov[r, k]
            for c in range(k + 1):
                dot += appended[k, c] * appended[r, c]
            scale = 2.0 * dot / vv
            sqrt_cov[r, k] = scale * v0 - sqrt_cov[r, k]  # reflected and negated with the diagonal: +norm
            for c in range(k + 1):
                appended[r, c] -= scale * appended[k, c]
        sqrt_cov[k, k] = norm


@njit(cache=True)
def sigma_point(x, sqrt_cov, column, step, point):
    """point = x + step s_column, step = +h or -h [units of x]: the points of (44)/(48)."""
    for i in range(x.shape[0]):
        point[i] = x[i] + step * sqrt_cov[i, column]


@njit(cache=True)
def divided_difference(plus, minus):
    """(44)/(48): (f(x + h s_j) - f(x - h s_j)) / 2h of one component, h = INTERVAL."""
    return (plus - minus) / (2.0 * INTERVAL)


@njit(cache=True)
def time_update(model, model_params, model_inputs, dt, x, sqrt_cov, sq, compound, point, value):
    """(42)-(45) in place: x_hat -> x_bar = f(x_hat, u), S_hat -> S_bar = tri([S_xx  S_v]) (units of x).

    model_inputs u over dt [s]; sq[n] the diagonal of S_v. Work: compound[n, >= 2n], point[n], value[n].
    """
    n = x.shape[0]
    h = INTERVAL
    for j in range(n):  # (44)
        sigma_point(x, sqrt_cov, j, h, point)
        transition(model, model_params, model_inputs, dt, point, value)
        for i in range(n):
            compound[i, j] = value[i]
        sigma_point(x, sqrt_cov, j, -h, point)
        transition(model, model_params, model_inputs, dt, point, value)
        for i in range(n):
            compound[i, j] = divided_difference(compound[i, j], value[i])
    for i in range(n):
        for j in range(n):
            compound[i, n + j] = 0.0
        compound[i, n + i] = sq[i]
    transition(model, model_params, model_inputs, dt, x, value)  # (42)
    for i in range(n):
        x[i] = value[i]
    triangularise(compound, n, 2 * n)  # (43)
    for i in range(n):
        for j in range(n):
            sqrt_cov[i, j] = compound[i, j]


@njit(cache=True)
def innovation_factor(model, model_params, y, x, sqrt_cov, sr, compound, syx, point, value, innovation):
    """(46)-(49) at x_bar: S_yx into syx[m, n], y - y_bar into innovation[m], S_y into compound[:m, :m].

    y[m] in the measurement's units, sr[m] the diagonal of S_w. Work: point[n], value[n].
    """
    n = x.shape[0]
    m = y.shape[0]
    h = INTERVAL
    for j in range(n):
        sigma_point(x, sqrt_cov, j, h, point)
        measurement(model, model_params, point, value[:m])
        for i in range(m):
            syx[i, j] = value[i]
        sigma_point(x, sqrt_cov, j, -h, point)
        measurement(model, model_params, point, value[:m])
        for i in range(m):
            syx[i, j] = divided_difference(syx[i, j], value[i])  # (48), both points at x_bar
    measurement(model, model_params, x, innovation)  # (46)
    for i in range(m):
        innovation[i] = y[i] - innovation[i]
    for i in range(m):
        for j in range(n):
            compound[i, j] = syx[i, j]
        for j in range(m):
            compound[i, n + j] = 0.0
        compound[i, n + i] = sr[i]
    triangularise(compound, m, n + m)  # (47): S_y = compound[:m, :m]


@njit(cache=True)
def kalman_gain(sqrt_cov, syx, compound, gain, n, m):
    """K[n, m] into gain: P_xy = S_bar S_yx^T (50), then K S_y S_y^T = P_xy (35) by two triangular solves.

    sqrt_cov S_bar[n, n], syx S_yx[m, n], compound[:m, :m] S_y (from innovation_factor).
    """
    for k in range(n):
        for i in range(m):
            acc = 0.0
            for j in range(n):
                acc += sqrt_cov[k, j] * syx[i, j]
            gain[k, i] = acc
        for i in range(m):  # forward: S_y z = p
            acc = gain[k, i]
            for j in range(i):
                acc -= compound[i, j] * gain[k, j]
            gain[k, i] = acc / compound[i, i]
        for i in range(m - 1, -1, -1):  # backward: S_y^T k = z
            acc = gain[k, i]
            for j in range(i + 1, m):
                acc -= compound[j, i] * gain[k, j]
            gain[k, i] = acc / compound[i, i]


@njit(cache=True)
def correct(x, sqrt_cov, sr, compound, syx, gain, innovation, m):
    """x_hat = x_bar + K (y - y_bar) (34); S_hat = tri([S_bar - K S_yx   K S_w]) (40), lower-triangular.

    In place on x[n] and sqrt_cov[n, n]; sr[m] the diagonal of S_w. Work: compound[n, >= n + m].
    """
    n = x.shape[0]
    for k in range(n):  # (34)
        acc = 0.0
        for i in range(m):
            acc += gain[k, i] * innovation[i]
        x[k] += acc
    for k in range(n):  # (40): S_hat = tri([S_bar - K S_yx, K S_w])
        for j in range(n):
            acc = sqrt_cov[k, j]
            for i in range(m):
                acc -= gain[k, i] * syx[i, j]
            compound[k, j] = acc
        for i in range(m):
            compound[k, n + i] = gain[k, i] * sr[i]
    triangularise(compound, n, n + m)
    for i in range(n):
        for j in range(n):
            sqrt_cov[i, j] = compound[i, j] if j <= i else 0.0


@njit(cache=True)
def dd1_step(model, model_params, model_inputs, dt, y, x, sqrt_cov, sq, sr,
             compound, syx, gain, point, value, innovation):
    """One DD1 step (time update with u over dt, then measurement update with y), in place.

    x[n] estimate, sqrt_cov[n, n] lower-triangular S with P = S S^T; sq[n], sr[m] diagonal square roots of
    Q and R; y[m]. Work: compound[n, >= 2n], syx[m, n], gain[n, m], point[n], value[n], innovation[m].
    Needs m <= n.
    """
    n = x.shape[0]
    m = y.shape[0]
    time_update(model, model_params, model_inputs, dt, x, sqrt_cov, sq, compound, point, value)  # (42)-(45)
    # measurement update (46)-(50), (34), (35), (40)
    innovation_factor(model, model_params, y, x, sqrt_cov, sr, compound, syx, point, value, innovation)
    kalman_gain(sqrt_cov, syx, compound, gain, n, m)
    correct(x, sqrt_cov, sr, compound, syx, gain, innovation, m)
    constrain(model, model_params, x)
