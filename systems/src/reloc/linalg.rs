//! The small dense linear algebra the pose solvers need: 6×6 symmetric systems and their eigenvalues, in f64.
// Index loops over matrix entries read as the formulas they implement.
#![allow(clippy::needless_range_loop)]

/// A symmetric 6×6 matrix, row-major.
pub type Mat6 = [[f64; 6]; 6];

/// Solves A x = b for symmetric positive definite A by Cholesky; `None` when A is not (numerically) positive
/// definite, i.e. the pose is not constrained in some direction.
pub fn solve_spd(a: &Mat6, b: &[f64; 6]) -> Option<[f64; 6]> {
    let mut l = [[0.0f64; 6]; 6];
    for i in 0..6 {
        for j in 0..=i {
            let mut sum = a[i][j];
            for k in 0..j {
                sum -= l[i][k] * l[j][k];
            }
            if i == j {
                // Relative to the diagonal's scale: a pivot this small has lost every digit to cancellation.
                if sum.is_nan() || sum <= 1e-12 * a[i][i].abs().max(1e-300) {
                    return None;
                }
                l[i][i] = sum.sqrt();
            } else {
                l[i][j] = sum / l[j][j];
            }
        }
    }
    let mut y = [0.0f64; 6];
    for i in 0..6 {
        let mut sum = b[i];
        for k in 0..i {
            sum -= l[i][k] * y[k];
        }
        y[i] = sum / l[i][i];
    }
    let mut x = [0.0f64; 6];
    for i in (0..6).rev() {
        let mut sum = y[i];
        for k in i + 1..6 {
            sum -= l[k][i] * x[k];
        }
        x[i] = sum / l[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Eigenvalues of a symmetric 6×6 matrix, ascending (cyclic Jacobi rotations; converges in a few sweeps for a
/// matrix this small).
pub fn symmetric_eigenvalues(a: &Mat6) -> [f64; 6] {
    let mut m = *a;
    for _sweep in 0..50 {
        let off: f64 = (0..6)
            .flat_map(|i| (0..6).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| m[i][j] * m[i][j])
            .sum();
        let diag: f64 = (0..6).map(|i| m[i][i] * m[i][i]).sum();
        if off <= 1e-24 * diag.max(1e-300) {
            break;
        }
        for p in 0..6 {
            for q in p + 1..6 {
                if m[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (m[q][q] - m[p][p]) / (2.0 * m[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..6 {
                    let (mkp, mkq) = (m[k][p], m[k][q]);
                    m[k][p] = c * mkp - s * mkq;
                    m[k][q] = s * mkp + c * mkq;
                }
                for k in 0..6 {
                    let (mpk, mqk) = (m[p][k], m[q][k]);
                    m[p][k] = c * mpk - s * mqk;
                    m[q][k] = s * mpk + c * mqk;
                }
            }
        }
    }
    let mut e = [0.0; 6];
    for i in 0..6 {
        e[i] = m[i][i];
    }
    e.sort_by(f64::total_cmp);
    e
}

/// A ← A + w·j·jᵀ and b ← b + w·r·j: one residual's share of the normal equations of least squares.
#[inline]
pub fn accumulate(a: &mut Mat6, b: &mut [f64; 6], j: &[f64; 6], r: f64, w: f64) {
    for i in 0..6 {
        let wj = w * j[i];
        for k in 0..=i {
            a[i][k] += wj * j[k];
        }
        b[i] += wj * r;
    }
}

/// Fills the upper triangle from the lower one that [`accumulate`] writes.
pub fn symmetrize(a: &mut Mat6) {
    for i in 0..6 {
        for k in i + 1..6 {
            a[i][k] = a[k][i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spd() -> Mat6 {
        // B Bᵀ + I for a fixed B.
        let b: Vec<[f64; 6]> = (0..6).map(|i| std::array::from_fn(|j| ((i * 7 + j * 3) % 5) as f64 - 2.0)).collect();
        let mut a = [[0.0; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = (0..6).map(|k| b[i][k] * b[j][k]).sum::<f64>() + if i == j { 1.0 } else { 0.0 };
            }
        }
        a
    }

    #[test]
    fn cholesky_solves_and_refuses_a_singular_system() {
        let a = spd();
        let x = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let b: [f64; 6] = std::array::from_fn(|i| (0..6).map(|k| a[i][k] * x[k]).sum());
        let got = solve_spd(&a, &b).unwrap();
        assert!(got.iter().zip(&x).all(|(g, x)| (g - x).abs() < 1e-9));
        let mut singular = [[0.0; 6]; 6];
        for i in 0..5 {
            singular[i][i] = 1.0;
        }
        assert!(solve_spd(&singular, &b).is_none());
    }

    #[test]
    fn jacobi_eigenvalues_of_a_rotated_diagonal_matrix() {
        // A Givens rotation of diag(1..6) has the same eigenvalues.
        let mut a = [[0.0; 6]; 6];
        for i in 0..6 {
            a[i][i] = (i + 1) as f64;
        }
        let (c, s) = (0.6f64, 0.8f64);
        let (p, q) = (1, 4);
        let mut r = a;
        for k in 0..6 {
            r[p][k] = c * a[p][k] - s * a[q][k];
            r[q][k] = s * a[p][k] + c * a[q][k];
        }
        let mut rr = r;
        for k in 0..6 {
            rr[k][p] = c * r[k][p] - s * r[k][q];
            rr[k][q] = s * r[k][p] + c * r[k][q];
        }
        let e = symmetric_eigenvalues(&rr);
        for (i, v) in e.iter().enumerate() {
            assert!((v - (i + 1) as f64).abs() < 1e-9, "{e:?}");
        }
    }
}
