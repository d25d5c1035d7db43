"""Closed-form eigen decomposition of symmetric 3 x 3 matrices, for the compiled kernels.

Every point's normal and every voxel's shape come from a 3 x 3 covariance. LAPACK through
``np.linalg.eigh`` costs an allocation and a library call each (about a microsecond inside a
numba loop, more than the rest of a point's work); the trigonometric solution of the
characteristic cubic (Smith 1961) and a cross product of two rows of ``A - lambda I`` cost a
few dozen flops. A distinct eigenvalue agrees with LAPACK to rounding; the two of a nearly
repeated pair to about 1e-8 of the spread (the arc cosine is steep there), where their
eigenvectors are ill-defined anyway. An eigenvector whose eigenvalue is repeated (to within
1e-6 of the spread) is not unique, and the functions below then pick a documented one.
"""

from __future__ import annotations

import math

from stacklsh.jit import njit

_THIRD_TURN = 2.0 * math.pi / 3.0


@njit(cache=True, inline="always")
def sym3_eigenvalues(a00, a01, a02, a11, a12, a22):
    """Eigenvalues of the symmetric matrix [[a00 a01 a02] [a01 a11 a12] [a02 a12 a22]],
    ascending."""
    q = (a00 + a11 + a22) / 3.0
    d0, d1, d2 = a00 - q, a11 - q, a22 - q
    off = a01 * a01 + a02 * a02 + a12 * a12
    p2 = d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off
    if p2 <= 1e-300:  # a multiple of the identity
        return q, q, q
    p = math.sqrt(p2 / 6.0)
    inv = 1.0 / p
    b00, b11, b22 = d0 * inv, d1 * inv, d2 * inv
    b01, b02, b12 = a01 * inv, a02 * inv, a12 * inv
    half_det = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = math.acos(min(max(half_det, -1.0), 1.0)) / 3.0
    high = q + 2.0 * p * math.cos(phi)
    low = q + 2.0 * p * math.cos(phi + _THIRD_TURN)
    return low, 3.0 * q - high - low, high


@njit(cache=True, inline="always")
def sym3_eigenvector(a00, a01, a02, a11, a12, a22, lam, scale):
    """Unit eigenvector of eigenvalue ``lam``, or (0, 0, 0) when ``lam`` is repeated (its
    eigenspace is a plane or more). ``scale`` (the spread of the eigenvalues) sets what
    counts as repeated.

    The vector is the longest cross product of two rows of ``A - lam I``: each is orthogonal
    to both rows, so to the row space, which is the orthogonal complement of the eigenvector.
    """
    b00, b11, b22 = a00 - lam, a11 - lam, a22 - lam
    # rows r0 = (b00, a01, a02), r1 = (a01, b11, a12), r2 = (a02, a12, b22)
    x0, y0, z0 = a01 * a12 - a02 * b11, a02 * a01 - b00 * a12, b00 * b11 - a01 * a01
    x1, y1, z1 = a01 * b22 - a02 * a12, a02 * a02 - b00 * b22, b00 * a12 - a01 * a02
    x2, y2, z2 = b11 * b22 - a12 * a12, a12 * a02 - a01 * b22, a01 * a12 - b11 * a02
    n0 = x0 * x0 + y0 * y0 + z0 * z0
    n1 = x1 * x1 + y1 * y1 + z1 * z1
    n2 = x2 * x2 + y2 * y2 + z2 * z2
    if n1 > n0 and n1 >= n2:
        x0, y0, z0, n0 = x1, y1, z1, n1
    elif n2 > n0:
        x0, y0, z0, n0 = x2, y2, z2, n2
    # a repeated pair comes out of the cubic split by up to ~1e-8 of the spread, so its cross
    # products are not zero but below ~1e-7 spread^2: treat under 1e-6 spread^2 as repeated
    tiny = 1e-6 * scale * scale
    if not n0 > tiny * tiny:
        return 0.0, 0.0, 0.0
    inv = 1.0 / math.sqrt(n0)
    return x0 * inv, y0 * inv, z0 * inv


@njit(cache=True, inline="always")
def _orthogonal_unit(x, y, z):
    # the unit vector orthogonal to (x, y, z) nearest +z (or +x when (x, y, z) is vertical)
    ux, uy, uz = -z * x, -z * y, 1.0 - z * z
    n = ux * ux + uy * uy + uz * uz
    if n < 1e-12:
        ux, uy, uz = 1.0 - x * x, -x * y, -x * z
        n = ux * ux + uy * uy + uz * uz
    inv = 1.0 / math.sqrt(n)
    return ux * inv, uy * inv, uz * inv


@njit(cache=True, inline="always")
def sym3_normal_and_axis(a00, a01, a02, a11, a12, a22):
    """Eigenvalues (ascending) and the unit eigenvectors of the smallest (the normal) and the
    largest (the principal axis) of a symmetric 3 x 3 matrix.

    Where the smallest eigenvalue is repeated (a line), the normal is the unit vector
    orthogonal to the axis nearest +z; where the largest is repeated (a disc), the axis is the
    one orthogonal to the normal nearest +z; an isotropic matrix gives normal +z, axis +x.
    """
    low, mid, high = sym3_eigenvalues(a00, a01, a02, a11, a12, a22)
    scale = high - low
    if not scale > 1e-300:
        return low, mid, high, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0
    nx, ny, nz = sym3_eigenvector(a00, a01, a02, a11, a12, a22, low, scale)
    ax, ay, az = sym3_eigenvector(a00, a01, a02, a11, a12, a22, high, scale)
    if nx == 0.0 and ny == 0.0 and nz == 0.0:
        nx, ny, nz = _orthogonal_unit(ax, ay, az)
    elif ax == 0.0 and ay == 0.0 and az == 0.0:
        ax, ay, az = _orthogonal_unit(nx, ny, nz)
    return low, mid, high, nx, ny, nz, ax, ay, az
